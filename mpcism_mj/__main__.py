import sys

from mpcism_mj.cli import main

sys.exit(main())
