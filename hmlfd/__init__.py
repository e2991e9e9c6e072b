"""hmlfd: hierarchical manipulation learning from demonstration, built on Drake.

The package follows the pipeline: `world` (models, scenario, station, task predicates),
`kinematics` (UR10 inverse kinematics), `recording` (scripted demonstrations and their datasets).
"""

from pathlib import Path

__version__ = "0.1.0"

REPO_ROOT = Path(__file__).resolve().parent.parent
MODELS_DIR = REPO_ROOT / "models"
DIAGRAMS_DIR = REPO_ROOT / "diagrams"
DEFAULT_SCENARIO = DIAGRAMS_DIR / "workcell.yaml"
