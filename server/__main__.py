"""``python -m server --host H --port P --data-dir D``."""
from server.main import main

main()
