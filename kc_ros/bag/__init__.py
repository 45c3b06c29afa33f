"""
The ``kc_bag`` command: one module per verb, the command line in `kc_ros.bag.cli`.
"""

from kc_ros.bag.cli import main

__all__ = ['main']
