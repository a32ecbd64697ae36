import sys

from studies.lv_motion.study import main

sys.exit(main())
