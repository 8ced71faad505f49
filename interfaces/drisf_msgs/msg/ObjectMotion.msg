# One instance's rigid motion between the two stereo sets of a pair (t0 -> t1), as solved by
# drisf_ros. Carried in drisf_msgs/ObjectMotionArray, whose header (stamp t1, frame_id the world
# frame, e.g. odom) every pose below is expressed in. Covariances are 6 x 6, row-major, in ROS
# order (x, y, z, rotation about x, y, z), as in geometry_msgs/PoseWithCovariance.

# status: whether the numbers below are an estimate. reason: the solver's own word for it
# (e.g. ok, static, not_rigid, too_few_points, occluded, ransac_failed, degenerate,
# cholesky_failed, nonfinite, ego_inconsistent).
uint8 STATUS_OK=0              # solved: the object moves by world_motion (moving says whether it moves)
uint8 STATUS_STATIC=1          # solved and indistinguishable from the background: it stands still
uint8 STATUS_NOT_RIGID=2       # its points do not move as one rigid body: no motion estimate
uint8 STATUS_TOO_FEW_POINTS=3  # too few valid (visible, unoccluded) points to solve
uint8 STATUS_FAILED=4          # the solve failed (RANSAC, degenerate, numerics, or ego motion)

int32 id                       # instance id (the value in the instance image); 0 is the background
uint8 status
string reason
bool moving                    # true when the object moves in the world frame (status OK only)

geometry_msgs/Pose pose        # centroid of the object's points at t1 (orientation identity)

# X_world(t1) = world_motion * X_world(t0) for the object's points. Its covariance is of the left
# perturbation [translation, rotation] (exp(d) * world_motion). Where there is no estimate
# (status not OK/STATIC) the motion is identity and the covariance's first element is -1.
geometry_msgs/Transform world_motion
float64[36] world_motion_covariance

# Velocity over t1 - t0 about the centroid: linear velocity of the centroid and angular velocity,
# in the header frame's axes (m/s, rad/s). No estimate: zero, covariance's first element -1.
geometry_msgs/Twist twist
float64[36] twist_covariance

uint32 points                  # points the solve used

string class_name              # the detector's class; '' when no detector gave one
float32 score                  # the detector's score; NaN when no detector gave one
