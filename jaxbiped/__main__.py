import sys

from jaxbiped.cli import main

sys.exit(main())
