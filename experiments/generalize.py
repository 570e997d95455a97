"""``make generalize``: train on a stream of random maps, plan on held-out maps (see ``jaxplan/generalize.py``).

python experiments/generalize.py [--sizes 5x5,8x8] [--seeds 4] [--steps N] [--out results/generalize] [--quick]
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a fresh clone too

from jaxplan.generalize import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
