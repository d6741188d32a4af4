import sys

from sonoservo.cli import main

sys.exit(main())
