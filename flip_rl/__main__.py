import sys

from flip_rl.cli import main

sys.exit(main())
