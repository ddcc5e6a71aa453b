import sys

from sb3_marl.zoo.cli import main

sys.exit(main())
