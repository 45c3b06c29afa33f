"""
The ROS graph side: the live node, message conversions, live replay and record.
"""
