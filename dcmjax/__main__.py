import sys

from dcmjax.cli import main

sys.exit(main())
