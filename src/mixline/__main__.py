import sys

from mixline.cli import main

sys.exit(main())
