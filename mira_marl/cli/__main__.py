"""``python -m mira_marl.cli``: the ``mira`` command."""

from mira_marl.cli import main

if __name__ == "__main__":
    main()
