"""``python -m dcuav.common.cli ...``, as ``dcuav ...``."""

import sys

from dcuav.common.cli import main

sys.exit(main())
