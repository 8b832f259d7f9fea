import sys

from torchrl_mgspa.cli import main

sys.exit(main())
