import sys

from rcmqp.cli import main

sys.exit(main())
