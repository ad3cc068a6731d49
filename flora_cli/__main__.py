"""``python -m flora_cli`` = ``flora``."""

import sys

from flora_cli.main import main

sys.exit(main())
