"""``python -m satp.cli`` = the ``satp`` command."""

from satp.cli import main

main()
