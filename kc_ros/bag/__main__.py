"""``python -m kc_ros.bag``: the kc_bag command."""

import sys

from kc_ros.bag.cli import main

sys.exit(main())
