"""The Foxglove layout of docs/foxglove-layout.json, built with the SDK's typed layouts
(`foxglove.layouts`), so that its panel and topic settings are the SDK's own: a 3D panel looking
down on the map (the frame ``map`` of `deploy/watch/foxglove_channels.py`) with every channel shown,
the belief coloured by P(target), beside the log panel on ``/miucb/log``.

The camera is centred on the paper teams' 40 m x 40 m map; on another map, pan or zoom once.
Regenerate the file after changing the channels (a test checks that it is current)::

    python3 -m deploy.watch.foxglove_layout > docs/foxglove-layout.json
"""

from __future__ import annotations

import json

import foxglove.layouts as fl

from deploy.watch.foxglove_channels import BELIEF, FRAME, LOG, SCHEMAS

CENTRE = (20.0, 20.0, 0.0)  # metres: the middle of the paper teams' map
DISTANCE = 60.0  # metres from the camera to the map: the whole 40 m map in view


def layout() -> fl.Layout:
    """The 3D panel (top-down) with every state channel, and the log panel."""
    topics: dict[str, fl.BaseRendererTopicSettings] = {
        BELIEF: fl.BaseRendererGridTopicSettings(
            visible=True, color_mode="colormap", color_map="turbo", color_field="p",
            min_value=0.0, max_value=1.0, draw_behind=True)}
    for topic, cls in SCHEMAS.items():
        if cls.__name__ == "SceneUpdate":
            topics[topic] = fl.BaseRendererSceneUpdateTopicSettings(visible=True)
    three_d = fl.ThreeDeePanel(
        title="mission (top-down, metres)",
        config=fl.ThreeDeeConfig(
            follow_tf=FRAME, fixed_frame=FRAME, follow_mode="follow-none",
            camera_state=fl.ThreeDeeCameraState(perspective=False, distance=DISTANCE,
                                                target_offset=CENTRE),
            topics=topics))
    log = fl.LogPanel(title="mission events", config=fl.LogConfig(topic_to_render=LOG))
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=three_d),
        fl.SplitItem(proportion=1, content=log)]))


def layout_json() -> str:
    """The layout as docs/foxglove-layout.json holds it (indented, one trailing newline)."""
    return json.dumps(json.loads(layout().to_json()), indent=2) + "\n"


if __name__ == "__main__":
    print(layout_json(), end="")
