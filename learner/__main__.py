import sys

from hil.learner.process import main

sys.exit(main())
