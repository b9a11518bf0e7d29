import sys

from benchmarks.cli import main

if __name__ == "__main__":  # the simulator spawns workers, which re-import the main module
    sys.exit(main())
