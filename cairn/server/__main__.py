"""``python -m cairn.server --host H --port P --data-dir D``."""
from cairn.server.main import main

main()
