import sys

from hcg.cli import main

sys.exit(main())
