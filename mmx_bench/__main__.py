import sys

from mmx_bench.cli import main

sys.exit(main())
