"""ROS 2 layer (the only rclpy imports): plant, reference, controller and tuner nodes, and the graph runner."""
