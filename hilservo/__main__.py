import sys

from hilservo.cli import main

sys.exit(main())
