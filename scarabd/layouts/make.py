"""`python -m scarabd.layouts.make`: write LAYOUT_PATH again from build_layout (the view extra)."""
import sys

from scarabd.layouts import main

if __name__ == "__main__":
    sys.exit(main())
