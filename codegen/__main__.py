"""``python -m codegen`` is the ``asmcgen`` command."""
import sys

from codegen.cli import main

sys.exit(main())
