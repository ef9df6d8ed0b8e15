import sys

from lucidgames.services.cli.main import main

sys.exit(main())
