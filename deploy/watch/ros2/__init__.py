"""ROS 2 sees the mission: the bus's messages as ROS 2 messages in the map frame
(`messages.py`, pure, with rosbags' type store), published live by one rclpy node (`bridge.py`,
`miucb ros2`) or written to a rosbag2 directory (`bag.py`, `miucb record --ros2`), the same
bytes on both; `rviz.py` generates the rviz2 configuration (docs/miucb.rviz). The ROS 2
wheels are the `ros2` extra: nothing outside this package imports them."""

EXTRA_HINT = ("needs the ros2 extra: python3 -m pip install -e '.[ros2]' in miucb's checkout "
              "(rclpy, its FastDDS middleware, the message packages and rosbags)")


def missing_extra() -> str | None:
    """None if the ros2 extra is installed, else the one line that says how to install it."""
    import importlib

    for module in ("rclpy", "rosbags", "nav_msgs.msg", "visualization_msgs.msg"):
        try:
            importlib.import_module(module)
        except ImportError:
            return f"{EXTRA_HINT}; {module.split('.')[0]} is not installed"
    return None
