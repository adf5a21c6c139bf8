"""``python -m liftcore.cli``: the domain commands (``liftmon`` adds the service's, ``app.cli``)."""

import sys

from liftcore.cli import main

sys.exit(main())
