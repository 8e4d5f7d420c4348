import sys

from facejax.cli import main

sys.exit(main())
