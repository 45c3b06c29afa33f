"""
The layout of kc_ros's output messages, shared by the CDR encoder and the rclpy builders.
"""

NS_PER_S = 1_000_000_000   # nanoseconds per second: stamps are int ns at the bag boundary
