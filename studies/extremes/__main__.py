import sys

from .study import main

if __name__ == "__main__":       # guarded: spawned pool workers import this module as __mp_main__
    sys.exit(main())
