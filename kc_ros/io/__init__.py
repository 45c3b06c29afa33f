"""
Files and bags without a ROS graph: C3D/TRC readers, MCAP reading and writing, the CDR
encoding and the output layout.
"""
