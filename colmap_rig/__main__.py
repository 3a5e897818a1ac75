"""``python -m colmap_rig`` → ``colmap_rig.cli.main``."""

from colmap_rig.cli import main

raise SystemExit(main())
