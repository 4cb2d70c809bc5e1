"""Which topics of a recording an ingest reads: the ones named, or the one of each kind.

Frames come from one PointCloud2 topic (``cloud``), or from a stereo pair of Image or
CompressedImage topics (``left``, ``right``) with their CameraInfo (by default the
``camera_info`` beside each image topic, as ROS's image transport publishes it). Odometry and
joint states are optional. A topic not named is picked when exactly one of its kind exists;
with several, naming one is required (the error lists them); ``"none"`` leaves odometry or
joint states out. A named topic that does not exist, or whose type cannot be what it is named
for, is an error that lists what the bag has.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict

from pipeline.errors import StalkbotError
from pipeline.recorded.bag import Bag

CLOUD = ("sensor_msgs/msg/PointCloud2",)
IMAGE = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
CAMERA_INFO = ("sensor_msgs/msg/CameraInfo",)
ODOMETRY = ("nav_msgs/msg/Odometry",)
JOINTS = ("sensor_msgs/msg/JointState",)
NONE = ("", "none")
"""A value of ``odometry`` or ``joints`` that means: do not read any."""

ROLES = {
    "cloud": ("a cloud", CLOUD),
    "left": ("a left image", IMAGE),
    "right": ("a right image", IMAGE),
    "left_info": ("the left camera's info", CAMERA_INFO),
    "right_info": ("the right camera's info", CAMERA_INFO),
    "odometry": ("odometry", ODOMETRY),
    "joints": ("joint states", JOINTS),
}


class IngestTopics(BaseModel):
    """The topics to read; None: picked from the bag (see the module doc)."""

    model_config = ConfigDict(extra="forbid")

    cloud: str | None = None
    left: str | None = None
    right: str | None = None
    left_info: str | None = None
    right_info: str | None = None
    odometry: str | None = None
    joints: str | None = None


def _short(t: str) -> str:
    return t.rsplit("/", 1)[-1]


def _listing(types: dict[str, str], kinds: tuple[str, ...] | None = None) -> str:
    rows = [f"{t} ({_short(m)})" for t, m in sorted(types.items()) if kinds is None or m in kinds]
    return ", ".join(rows) if rows else "none"


def _check(bag: Bag, topic: str, role: str) -> str:
    types = bag.topics()
    what, kinds = ROLES[role]
    if topic not in types:
        raise bag.error(f"no topic {topic}; the bag has: {_listing(types)}")
    if types[topic] not in kinds:
        raise bag.error(
            f"topic {topic} is {types[topic]}, which cannot be {what} (that takes "
            f"{' or '.join(kinds)}; the bag has: {_listing(types, kinds)})"
        )
    bag.require_definition(topic)
    if bag.count([topic]) == 0:
        raise bag.error(f"topic {topic} has no messages")
    return topic


def _pick(bag: Bag, role: str, option: str) -> str | None:
    """The one topic of ``role``'s kind, None if there is none, an error if there are more."""
    _, kinds = ROLES[role]
    found = [t for t, m in sorted(bag.topics().items()) if m in kinds]
    if len(found) > 1:
        raise bag.error(
            f"{len(found)} {'/'.join(_short(k) for k in kinds)} topics: {', '.join(found)}; "
            f"choose one with {option}" + (" (or none)" if role in ("odometry", "joints") else "")
        )
    return _check(bag, found[0], role) if found else None


def _camera_info(bag: Bag, image_topic: str, given: str | None, role: str) -> str:
    if given:
        return _check(bag, given, role)
    base = image_topic
    if bag.topics()[image_topic].endswith("CompressedImage") and base.endswith("/compressed"):
        base = base[: -len("/compressed")]
    sibling = base.rsplit("/", 1)[0] + "/camera_info"
    if sibling in bag.topics():
        return _check(bag, sibling, role)
    raise bag.error(
        f"no CameraInfo for {image_topic}: {sibling} is not in the bag; name the left and right "
        f"camera's with --camera-info-topic twice (CameraInfo topics: "
        f"{_listing(bag.topics(), CAMERA_INFO)})"
    )


def _stereo_pick(bag: Bag) -> tuple[str, str] | None:
    images = [t for t, m in sorted(bag.topics().items()) if m in IMAGE]
    left = [t for t in images if "left" in t.lower()]
    right = [t for t in images if "right" in t.lower()]
    return (left[0], right[0]) if len(left) == 1 and len(right) == 1 else None


def resolve_topics(bag: Bag, given: IngestTopics) -> IngestTopics:
    """Every topic the ingest reads, checked against the bag (see the module doc)."""
    stereo_given = given.left is not None or given.right is not None
    if given.cloud and stereo_given:
        raise StalkbotError(
            "give a cloud topic or a stereo pair's image topics, not both: frames come from one"
        )
    out = IngestTopics()
    if stereo_given:
        if not (given.left and given.right):
            raise StalkbotError("a stereo pair needs both --left-topic and --right-topic")
        out.left, out.right = _check(bag, given.left, "left"), _check(bag, given.right, "right")
    elif given.cloud:
        out.cloud = _check(bag, given.cloud, "cloud")
    else:
        out.cloud = _pick(bag, "cloud", "--cloud-topic")
        if out.cloud is None:
            pair = _stereo_pick(bag)
            if pair is None:
                raise bag.error(
                    "no PointCloud2 topic, and no one left and one right image topic to pair; "
                    f"name them (the bag has: {_listing(bag.topics())})"
                )
            out.left, out.right = _check(bag, pair[0], "left"), _check(bag, pair[1], "right")
    if out.left is not None and out.right is not None:
        out.left_info = _camera_info(bag, out.left, given.left_info, "left_info")
        out.right_info = _camera_info(bag, out.right, given.right_info, "right_info")
        if out.left == out.right or out.left_info == out.right_info:
            raise StalkbotError(
                f"the left and right topics must differ (images {out.left}, {out.right}; "
                f"camera info {out.left_info}, {out.right_info})"
            )
    for role, option in (("odometry", "--odometry-topic"), ("joints", "--joint-topic")):
        value = getattr(given, role)
        if value is not None and value.strip().lower() in NONE:
            continue
        setattr(out, role, _check(bag, value, role) if value else _pick(bag, role, option))
    return out
