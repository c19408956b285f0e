"""``python -m mpcism_mj.campaign CONFIG ...``: the same command as ``mpcism-mj campaign``."""

import sys

from mpcism_mj.campaign.cli import main, parse_args

sys.exit(main(parse_args(sys.argv[1:])))
