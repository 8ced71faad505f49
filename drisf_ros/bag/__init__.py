"""Bags: reading and writing rosbag2 / ROS 1 bags (``io``) and the bag-to-bag replay (``replay``)."""
