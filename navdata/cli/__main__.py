"""`python -m navdata.cli ...` is the installed `navdata` command."""

import sys

from navdata.cli.main import main

sys.exit(main())
