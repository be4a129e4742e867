"""``python -m satp`` = the ``satp`` command."""

from satp.cli import main

main()
