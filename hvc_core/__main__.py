import sys

from hvc_core.cli import main

sys.exit(main())
