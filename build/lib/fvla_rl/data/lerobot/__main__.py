import sys

from fvla_rl.data.lerobot.importer import main

sys.exit(main())
