"""Build the feature atlas for a set of houses; a shim over hnr_taichi.cli.atlas.

python scripts/build_atlas.py --seeds 2000-2063 --out runs/atlas --workers 2
"""

import sys

from hnr_taichi.cli.atlas import main

if __name__ == "__main__":
    sys.exit(main())
