"""The ROS-facing layer: message-level stream (inputs, pairing, outputs) and the rclpy node.

Only ``node.py`` (and ``qos.py``) import rclpy; the rest reads messages by their fields, so the
bag replay (``drisf_ros.bag``) runs the same code on rosbags-decoded messages.
"""
