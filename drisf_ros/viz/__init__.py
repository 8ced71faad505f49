"""Pictures of the outputs (colour maps, the instance palette); no ROS, no evaluation."""
