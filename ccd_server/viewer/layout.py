"""The Foxglove layout that opens the viewer's panels (``docs/foxglove_layout.json``).

Built with the SDK's typed layout models (``foxglove.layouts``) so the keys are the app's own;
``python -m ccd_server.viewer.layout docs/foxglove_layout.json`` rewrites the file and
``tests/test_viewer_layout.py`` checks that it is current. Panels: a top-down 3D view of
``map`` (the fuzzy map's S as a turbo colour map, robots, plans, sensors, obstacles), the
CCD status as raw JSON, and a plot of the map version and the applied readings.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import foxglove.layouts as fl


def foxglove_layout() -> dict:
    grid = fl.BaseRendererGridTopicSettings(visible=True, color_mode="colormap", color_field="S",
                                            color_map="turbo", min_value=0.0, max_value=1.0,
                                            frame_locked=True, draw_behind=True)
    occupancy = fl.BaseRendererGridTopicSettings(visible=False, color_mode="colormap", color_field="occupancy",
                                                 color_map="turbo", min_value=-1.0, max_value=100.0,
                                                 draw_behind=True)
    scenes = {t: fl.BaseRendererSceneUpdateTopicSettings(visible=True)
              for t in ("/robots", "/plans", "/sensors", "/obstacles")}
    three_d = fl.ThreeDeePanel(title="fuzzy map (S) and the scene", config=fl.ThreeDeeConfig(
        topics={"/map": grid, "/map/occupancy": occupancy, **scenes},
        follow_tf="map", fixed_frame="map", follow_mode="follow-none",
        camera_state=fl.ThreeDeeCameraState(perspective=False, distance=12.0, target=(2.5, 2.5, 0.0),
                                            phi=0.0, theta_offset=0.0)))
    status = fl.RawMessagesPanel(title="CCD status", config=fl.RawMessagesConfig(topic_path="/status",
                                                                                 expansion="all"))
    plot = fl.PlotPanel(title="map version, readings applied", config=fl.PlotConfig(paths=[
        fl.PlotSeries(value="/status.map_version", label="map version", timestamp_method="receiveTime"),
        fl.PlotSeries(value="/status.readings_applied", label="readings applied", timestamp_method="receiveTime"),
    ]))
    layout = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=three_d),
        fl.SplitItem(proportion=1, content=fl.SplitContainer(direction="column", items=[
            fl.SplitItem(proportion=2, content=status), fl.SplitItem(proportion=1, content=plot)])),
    ]))
    return json.loads(layout.to_json())


def layout_text() -> str:
    return json.dumps(foxglove_layout(), indent=2, sort_keys=True) + "\n"


if __name__ == "__main__":  # python -m ccd_server.viewer.layout docs/foxglove_layout.json
    if len(sys.argv) != 2:
        print("usage: python -m ccd_server.viewer.layout FILE.json", file=sys.stderr)
        sys.exit(2)
    Path(sys.argv[1]).write_text(layout_text(), encoding="utf-8")
    print(sys.argv[1])
