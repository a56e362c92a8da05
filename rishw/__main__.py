import sys

from rishw.cli import main

sys.exit(main())
