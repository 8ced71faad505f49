"""Which input topic plays which role in a replay: the four synchronised stereo topics, found by
suffix or named with ``--topic-map``, and the optional instances mask and ground-truth pose."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from drisf_ros.bag.replay_options import ReplayError

__all__ = ['GT_POSE_TOPIC', 'DEFAULT_SUFFIXES', 'ROLES', 'OPTIONAL_ROLES', 'TopicRoles', 'find_topics', 'parse_topic_map']

GT_POSE_TOPIC = '/ground_truth/camera_pose'

# Role -> default topic suffix (images also match '<suffix>/compressed').
DEFAULT_SUFFIXES: dict[str, str] = {
    'left_image': 'left/image_rect',
    'right_image': 'right/image_rect',
    'left_info': 'left/camera_info',
    'right_info': 'right/camera_info',
}
ROLES = ('left_image', 'right_image', 'left_info', 'right_info')
OPTIONAL_ROLES = ('instances', 'gt_pose')
_IMAGE_TYPES = ('sensor_msgs/msg/Image', 'sensor_msgs/msg/CompressedImage')
_ROLE_TYPES = {
    'left_image': _IMAGE_TYPES,
    'right_image': _IMAGE_TYPES,
    'left_info': ('sensor_msgs/msg/CameraInfo',),
    'right_info': ('sensor_msgs/msg/CameraInfo',),
    'instances': ('sensor_msgs/msg/Image',),
    'gt_pose': ('geometry_msgs/msg/PoseStamped',),
}


@dataclass(frozen=True)
class TopicRoles:
    left_image: str
    right_image: str
    left_info: str
    right_info: str
    instances: str | None = None
    gt_pose: str | None = None

    def inputs(self) -> list[str]:
        """The four synchronised topics, in sync input order."""
        return [self.left_image, self.right_image, self.left_info, self.right_info]


def _matches(topic: str, suffix: str) -> bool:
    suffix = suffix.strip('/')
    return topic.strip('/') == suffix or topic.endswith('/' + suffix)


def find_topics(topics: dict[str, str], topic_map: dict[str, str] | None = None, *,
                suffixes: dict[str, str] | None = None) -> TopicRoles:
    """Pick the topic of every role from a bag's ``{topic: type}``.

    ``topic_map`` gives a role's topic explicitly; otherwise a role takes the one topic of the
    right type whose name ends in its suffix (for images also suffix + '/compressed'; raw Image
    is preferred when both exist in one namespace). ``gt_pose`` defaults to
    ``/ground_truth/camera_pose`` when present; ``instances`` is only used when mapped.
    """
    topic_map = dict(topic_map or {})
    suffixes = {**DEFAULT_SUFFIXES, **(suffixes or {})}
    unknown = sorted(set(topic_map) - set(ROLES) - set(OPTIONAL_ROLES))
    if unknown:
        msg = f'unknown --topic-map role(s) {unknown}; roles are {", ".join(ROLES + OPTIONAL_ROLES)}'
        raise ReplayError(msg)
    listing = ', '.join(f'{t} ({ty})' for t, ty in sorted(topics.items())) or 'none'
    chosen: dict[str, str | None] = {}
    for role in ROLES + OPTIONAL_ROLES:
        if role in topic_map:
            chosen[role] = _mapped_topic(role, topic_map[role], topics, listing)
        elif role == 'instances':
            chosen[role] = None
        elif role == 'gt_pose':
            chosen[role] = GT_POSE_TOPIC if topics.get(GT_POSE_TOPIC) in _ROLE_TYPES[role] else None
        else:
            chosen[role] = _topic_by_suffix(role, suffixes[role], topics, listing)
    return TopicRoles(**chosen)  # type: ignore[arg-type]


def _mapped_topic(role: str, name: str, topics: dict[str, str], listing: str) -> str:
    """The topic ``--topic-map role=name`` names, checked to exist with the role's type."""
    if name not in topics:
        msg = f'--topic-map {role}={name}: the bag has no such topic; its topics: {listing}'
        raise ReplayError(msg)
    if topics[name] not in _ROLE_TYPES[role]:
        msg = f'--topic-map {role}={name}: topic has type {topics[name]}; expected {" or ".join(_ROLE_TYPES[role])}'
        raise ReplayError(msg)
    return name


def _topic_by_suffix(role: str, suffix: str, topics: dict[str, str], listing: str) -> str:
    """The one topic of the role's type ending in ``suffix`` (images: or in suffix + '/compressed')."""
    raw = [t for t, ty in topics.items() if ty in _ROLE_TYPES[role] and _matches(t, suffix)]
    comp = [t for t, ty in topics.items()
            if ty in _ROLE_TYPES[role] and role.endswith('image') and _matches(t, suffix + '/compressed')]
    # Raw preferred over the compressed twin of the same namespace.
    cands = sorted(raw) + [c for c in sorted(comp) if c[: -len('/compressed')] not in raw]
    if len(cands) != 1:
        what = 'no topic' if not cands else f'{len(cands)} topics ({", ".join(cands)})'
        msg = (f'{role}: {what} of type {" or ".join(_ROLE_TYPES[role])} ending in {suffix!r}; '
               f'name it with --topic-map {role}=/topic. The bag holds: {listing}')
        raise ReplayError(msg)
    return cands[0]


def parse_topic_map(items: Iterable[str]) -> dict[str, str]:
    """``--topic-map`` values (repeatable, each comma-separated ``role=/topic``) -> {role: topic}."""
    out: dict[str, str] = {}
    for item in items:
        for part in item.split(','):
            if not part.strip():
                continue
            role, sep, topic = part.partition('=')
            if not sep or not topic.strip():
                msg = f"--topic-map entries look like role=/topic (e.g. left_image=/cam/left/image_rect); got {part!r}"
                raise ReplayError(msg)
            out[role.strip()] = topic.strip()
    return out
