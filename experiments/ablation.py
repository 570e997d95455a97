"""``make ablation``: ``jaxplan.experiments.ablation`` as a script (``--help`` lists its options)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # runs from a fresh clone too
from jaxplan.experiments.ablation import main  # noqa: E402

sys.exit(main())
