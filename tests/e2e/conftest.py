"""The end-to-end tests share `doc_blocks` (next to this file) without making tests/ a package."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
