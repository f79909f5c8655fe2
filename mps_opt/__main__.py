import sys

from mps_opt.cli import main

sys.exit(main())
