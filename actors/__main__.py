import sys

from hil.actors.process import main

sys.exit(main())
