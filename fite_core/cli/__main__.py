import sys

from fite_core.cli import main

sys.exit(main())
