import sys

from incom.cli import main

sys.exit(main())
