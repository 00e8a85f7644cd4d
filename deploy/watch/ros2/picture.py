"""What a ROS 2 viewer draws from a rosbag2 of the bridge's topics, drawn with matplotlib
(rviz2 is not installable here), beside `miucb plot` of the same run:

    python3 -m deploy.watch.ros2.picture BAG_DIR RUN_DIR -o OUT.png

Left: the last /miucb/belief OccupancyGrid (P(target) = value / 99 in blue, obstacles black),
every robot's last /miucb/<robot>/path and plan, its last goal pose, and the last
/miucb/markers' robots, sensor rings and confirmed targets, all in the map frame as read back
from the bag. Right: `miucb plot RUN_DIR` at its last step. The two should be one picture.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def last_messages(bag: Path) -> dict[str, object]:
    """The last message of every topic of a rosbag2 directory, decoded."""
    from rosbags.rosbag2 import Reader

    from deploy.watch.ros2.messages import STORE

    last: dict[str, tuple[str, bytes]] = {}
    with Reader(bag) as reader:
        for conn, _, raw in reader.messages():
            last[conn.topic] = (conn.msgtype, bytes(raw))
    return {t: STORE.deserialize_cdr(raw, msgtype) for t, (msgtype, raw) in last.items()}


def draw_bag(ax, msgs: dict[str, object]) -> None:
    """The bag's picture on `ax` (map-frame metres)."""
    import matplotlib.colors as mcolors
    import numpy as np

    from deploy.plot.style import belief_colors

    grid = msgs["/miucb/belief"]
    info = grid.info
    w, h, res = info.width, info.height, info.resolution
    ox, oy = info.origin.position.x, info.origin.position.y
    data = np.asarray(grid.data, dtype=float).reshape(h, w)
    p = np.ma.masked_where(data == 100, data / 99.0)
    extent = (ox, ox + w * res, oy, oy + h * res)
    cmap, norm = belief_colors()
    ax.imshow(p, origin="lower", extent=extent, cmap=cmap, norm=norm, interpolation="nearest")
    ax.imshow(np.ma.masked_where(data != 100, data), origin="lower", extent=extent,
              cmap=mcolors.ListedColormap(["black"]), interpolation="nearest")
    markers = msgs.get("/miucb/markers")
    colors = {}
    for m in markers.markers if markers is not None else []:
        rgb = (m.color.r, m.color.g, m.color.b)
        if m.ns == "robots":
            ax.plot(m.pose.position.x, m.pose.position.y, "o", color=rgb, ms=9, mec="white")
        elif m.ns == "labels":
            colors[m.text] = rgb
        elif m.ns.startswith("sensors/"):
            xs, ys = [q.x for q in m.points], [q.y for q in m.points]
            ax.plot(xs, ys, color=rgb, lw=0.8, alpha=m.color.a)
        elif m.ns == "targets":
            ax.plot(m.pose.position.x, m.pose.position.y, "*", color="#ffd21f", ms=16,
                    mec="black")
    for topic, msg in msgs.items():
        parts = topic.strip("/").split("/")
        if len(parts) == 3 and parts[0] == "miucb" and parts[2] in ("path", "plan"):
            rgb = colors.get(parts[1], (0.5, 0.5, 0.5))
            xs = [q.pose.position.x for q in msg.poses]
            ys = [q.pose.position.y for q in msg.poses]
            if parts[2] == "path":
                ax.plot(xs, ys, color=rgb, lw=2)
            else:
                ax.plot(xs, ys, color=rgb, lw=1, ls="--", alpha=0.8)
        elif len(parts) == 2 and parts[1] == "goal_pose":
            rgb = colors.get(parts[0], (0.5, 0.5, 0.5))
            ax.plot(msg.pose.position.x, msg.pose.position.y, "x", color=rgb, ms=8, mew=2)
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, map frame)")
    ax.set_ylabel("y (m, map frame)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m deploy.watch.ros2.picture",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("bag", type=Path, help="a rosbag2 directory written by record --ros2")
    ap.add_argument("run", type=Path, help="the same mission's run directory (miucb up --out)")
    ap.add_argument("-o", "--output", required=True)
    a = ap.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from deploy.plot.mission import plot

    side = a.output + ".plot.png"
    plot(str(a.run), None, side)
    msgs = last_messages(a.bag)
    fig, (left, right) = plt.subplots(1, 2, figsize=(14, 7))
    draw_bag(left, msgs)
    left.set_title(f"ROS 2 messages read back from the rosbag2 {a.bag.name}", fontsize=10)
    right.imshow(plt.imread(side))
    right.axis("off")
    right.set_title("miucb plot of the same run, last step")
    fig.tight_layout()
    fig.savefig(a.output, dpi=90, bbox_inches="tight")
    Path(side).unlink()
    print(f"wrote {a.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
