import sys

from sb3_marl.zoo.train import main

sys.exit(main())
