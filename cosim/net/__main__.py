"""``python -m cosim.net``: host agent or helper nodes in this process (see cosim.net.host)."""

from cosim.net.host import main

raise SystemExit(main())
