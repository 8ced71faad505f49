"""QoS profiles of the node and the log line for an incompatible publisher.

Inputs are RELIABLE by default: measured here (DESIGN.md, "Transport pitfall"), a best-effort
subscriber received none of the 1.4 MB images of a default (reliable) publisher in another
process, a reliable one all of them. A reliable subscription cannot match a best-effort
publisher; :func:`incompatible_qos_message` names the parameter that fixes it.
Every profile can be overridden by parameters (rclpy QoS overriding options):
``qos_overrides.<resolved topic>.subscription.{reliability,history,depth}``.
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_policy_name_from_kind
from rclpy.qos_overriding_options import QoSOverridingOptions

__all__ = ['IMAGE_QOS', 'INFO_QOS', 'OUTPUT_QOS', 'TF_QOS', 'TF_STATIC_QOS', 'overriding_options', 'override_parameter', 'incompatible_qos_message']

# Input images: reliable, a few sets deep (the synchroniser holds the rest).
IMAGE_QOS = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
INFO_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
# Outputs: reliable (both reliable and best-effort subscribers match), shallow: each is a full image.
OUTPUT_QOS = QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
# /tf and /tf_static as tf2's broadcasters offer them (not overridable: every tf2 listener expects these).
TF_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST)
TF_STATIC_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL)


def overriding_options() -> QoSOverridingOptions:
    """History, depth and reliability settable as ``qos_overrides...`` parameters."""
    return QoSOverridingOptions.with_default_policies()


def override_parameter(topic: str, policy: str = 'reliability', entity: str = 'subscription') -> str:
    """Name of the QoS override parameter of a resolved topic, e.g.
    ``qos_overrides./left/image_rect.subscription.reliability``."""
    return f'qos_overrides.{topic}.{entity}.{policy}'


def incompatible_qos_message(topic: str, policy_kind: object, total: int) -> str:
    """The log line for a publisher whose QoS this subscription cannot match."""
    try:
        policy = qos_policy_name_from_kind(policy_kind)
    except (TypeError, ValueError, KeyError):
        policy = str(policy_kind)
    text = (
        f'incompatible QoS: a publisher on {topic} cannot match this subscription '
        f'(policy {policy}, {total} time(s)); no messages will arrive from it. '
    )
    if 'RELIABILITY' in policy.upper():
        text += (
            f'The publisher is best effort and this subscription reliable: restart the node with '
            f'-p {override_parameter(topic)}:=best_effort (and, for large images with best effort, '
            f'use the DDS profile drisf_ros/config/large_images_fastdds.xml), or make the publisher reliable.'
        )
    else:
        text += f'Change the subscription with the parameters qos_overrides.{topic}.subscription.<policy>.'
    return text
