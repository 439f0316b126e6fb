"""``python -m data.synthetic``: the generator's command line (data/synthetic/generate.py)."""

import sys

from data.synthetic.generate import main

sys.exit(main())
