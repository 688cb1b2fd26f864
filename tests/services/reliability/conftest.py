from __future__ import annotations

import sys
from pathlib import Path

# --import-mode=importlib keeps test directories off sys.path; the reliability suite shares
# reliability_helpers.py, next to this file.
sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parents[1] / "admin"))  # admin_helpers.py
