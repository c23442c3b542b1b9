import sys

from idcmm.daemon.cli import main

sys.exit(main())
