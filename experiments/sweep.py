"""``make sweep``: the multi-seed sweep runner (see ``jaxplan/sweep.py`` for the options).

python experiments/sweep.py --algorithms dqn,double --maps paper-5x5,random-8x8 --seeds 32
"""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a fresh clone too

from jaxplan.sweep import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
