"""``python -m tem_continual.cli``: the same command line as ``tem-continual``."""

from tem_continual.cli import main

main()
