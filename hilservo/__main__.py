import sys

from hilservo.cli.main import main

sys.exit(main())
