import sys

from perfcap.cli.main import main

sys.exit(main())
