# Every instance drisf_ros solved for one stereo pair, published once per pair (empty list when
# there are none). header.stamp: t1 (the later set); header.frame_id: the world frame (e.g. odom)
# that the objects' poses, motions and twists are expressed in.
std_msgs/Header header
ObjectMotion[] objects
