"""``python -m sb3_causaldyna.experiments`` = ``causaldyna-experiment``."""

import sys

from sb3_causaldyna.experiments.runner import main

if __name__ == "__main__":
    sys.exit(main())
