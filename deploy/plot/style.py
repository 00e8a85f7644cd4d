"""The colours and markers of every drawing of a mission (mission.py, terms.py, and the
Foxglove channels of deploy/watch): a robot keeps its colour in all of them."""

from __future__ import annotations

from miucb_world.kernel.scenario import Scenario

# Colours that stay apart: their hues at least 30 degrees from each other (CIELAB), or, for
# white and grey, their lightness; clear of the dark belief and of the yellow targets. Each
# role class takes its own first (the paper's red, green, white), then the next free one.
RED, GREEN, WHITE = "#e8372c", "#3cdc4a", "#ffffff"
ORANGE, CYAN, MAGENTA, VIOLET, MINT, GREY = ("#ff9f1c", "#22d3ee", "#ff4fd8", "#a78bfa",
                                             "#3ef0c8", "#9e9e9e")
PALETTE = (RED, GREEN, WHITE, ORANGE, CYAN, MAGENTA, VIOLET, MINT, GREY)
ROLE_COLOURS = {"both": (RED, ORANGE, MAGENTA), "task": (GREEN, CYAN, VIOLET, MINT),
                "scout": (WHITE, GREY)}
ROLE_MARKERS = {"both": "o", "task": "s", "scout": "^"}
NAMED = {"red": RED, "green": GREEN, "white": WHITE, "orange": ORANGE, "cyan": CYAN,
         "magenta": MAGENTA, "violet": VIOLET, "mint": MINT, "grey": GREY}


def role_class(robot) -> str:
    """"both" (scout and task), "task" or "scout": what picks a robot's marker and colours."""
    return "both" if robot.is_scout and robot.is_task else ("task" if robot.is_task else "scout")


def robot_colors(scenario: Scenario) -> dict[str, str]:
    """A colour per robot, none shared while the palette lasts (a team of more than
    len(PALETTE) robots repeats them). A robot named after a palette colour has it (teams
    name robots by colour, and a key reading "orange" beside a green line misleads, as when a
    composition study makes orange task-only); the others take their role class's first free
    colour, else the palette's."""
    out = {r.id: NAMED[r.id] for r in scenario.robots if r.id in NAMED}
    for k, r in enumerate(scenario.robots):
        if r.id in out:
            continue
        used = set(out.values())
        free = [c for c in (*ROLE_COLOURS[role_class(r)], *PALETTE) if c not in used]
        out[r.id] = free[0] if free else PALETTE[k % len(PALETTE)]
    return {r.id: out[r.id] for r in scenario.robots}


def belief_colors():
    """The belief's colour map and norm (dark: unlikely; a power norm, so that the low
    probabilities most cells have are told apart): every picture of a belief uses them."""
    from matplotlib.colors import LinearSegmentedColormap, PowerNorm

    cmap = LinearSegmentedColormap.from_list("belief", ["#0b1a3a", "#2a5a9e", "#7fb3e6",
                                                        "#e6f2ff"])
    return cmap, PowerNorm(gamma=0.4, vmin=0.0, vmax=1.0)
