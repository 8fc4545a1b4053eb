import sys

from jshear.cli import main

sys.exit(main())
