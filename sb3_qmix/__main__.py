"""``python -m sb3_qmix``: the ``sb3-qmix`` command line."""

from sb3_qmix.cli import main

raise SystemExit(main())
