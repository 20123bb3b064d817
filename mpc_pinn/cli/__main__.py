"""``python -m mpc_pinn.cli``: the ``mpc-pinn`` command."""

import sys

from mpc_pinn.cli import main

if __name__ == "__main__":
    sys.exit(main())
