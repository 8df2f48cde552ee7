"""A Foxglove layout for MAO-Pose sessions (foxglove-sdk's layout API): the 3D panel on the dome
with skeletons, truth, cameras and viewpoints visible, one camera's keypoints over its image
frame, and the per-tick figures. Written to deploy/foxglove/maopose-layout.json by
`python -m maopose.record.layout`; import it in Foxglove (Layouts -> Import from file)."""

import sys

import foxglove.layouts as fl

from .scene import (TOPIC_CAMERAS, TOPIC_DOME, TOPIC_POSE3D, TOPIC_REFINED, TOPIC_STATS, TOPIC_TRUTH, WORLD,
                    calibration_topic, keypoints_topic)


def maopose_layout(camera=0):
    scene_topics = {t: fl.BaseRendererSceneUpdateTopicSettings(visible=True)
                    for t in (TOPIC_POSE3D, TOPIC_TRUTH, TOPIC_REFINED, TOPIC_CAMERAS, TOPIC_DOME)}
    # the whole dome from above its rim, floor at the bottom; the frusta carry the cameras' names,
    # and the app's lines from a frame to its children are grey, not the frusta's yellow
    camera_state = fl.ThreeDeeCameraState(distance=11.0, phi=55.0, theta_offset=30.0, target_offset=(0.0, 0.0, 0.5))
    three_d = fl.ThreeDeePanel(title="dome, cameras, skeletons", config=fl.ThreeDeeConfig(
        topics=scene_topics, follow_tf=WORLD, fixed_frame=WORLD, camera_state=camera_state,
        scene=fl.BaseRendererSceneSettings(transforms=fl.BaseRendererTransforms(show_label=False, line_color="#b0b4bc"))))
    image = fl.ImagePanel(title=f"camera {camera}: 2D keypoints", config=fl.ImageConfig(image_mode=fl.ImageModeConfig(
        calibration_topic=calibration_topic(camera),
        annotations={keypoints_topic(camera): fl.ImageAnnotationSettings(visible=True)})))
    plot = fl.PlotPanel(title="per tick", config=fl.PlotConfig(paths=[
        fl.PlotSeries(value=f"{TOPIC_STATS}.mpjpe_mm", label="MPJPE (mm)"),
        fl.PlotSeries(value=f"{TOPIC_STATS}.capture_to_commit_ms", label="capture->commit (ms)")], show_legend=True))
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=2, content=three_d),
        fl.SplitItem(proportion=1, content=fl.SplitContainer(direction="column", items=[
            fl.SplitItem(content=image), fl.SplitItem(content=plot)]))]))


if __name__ == "__main__":
    sys.stdout.write(maopose_layout().to_json() + "\n")
