"""``python -m coexos_id.cli``: the same as the ``coexos-id`` command."""

import sys

from coexos_id.cli.main import main

sys.exit(main())
