import sys

from physdepth.cli import main

sys.exit(main())
