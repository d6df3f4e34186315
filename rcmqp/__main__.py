import sys

from rcmqp.cli.main import main

sys.exit(main())
