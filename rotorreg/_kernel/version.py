#!/usr/bin/env python3
"""Print rotorreg's version (``__version__`` in rotorreg/__init__.py) for meson.build's project()."""

import pathlib
import re
import sys

text = (pathlib.Path(__file__).resolve().parents[1] / "__init__.py").read_text(encoding="utf-8")
sys.stdout.write(re.search(r'^__version__ = "([^"]+)"', text, re.M).group(1) + "\n")
