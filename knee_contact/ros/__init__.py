"""ROS 2 nodes of knee_contact: thin wrappers that convert messages and call the core.

Importing this subpackage needs rclpy (a ROS 2 install, or the ROS 2 Kilted wheels that
``make`` installs into .venv); the rest of knee_contact does not.
"""
