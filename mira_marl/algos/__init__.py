"""The algorithms. Each module registers its own (``registry``); importing this package
registers every built-in one."""

from mira_marl.algos import coma, controls, maac, maddpg, mambpo, masac, mira, vdn
from mira_marl.algos.registry import put_in_order

__all__ = ["coma", "controls", "maac", "maddpg", "mambpo", "masac", "mira", "vdn"]

# The order ``--algo`` lists the built-ins in, and the order of their groups in
# ``TrainConfig``: that of every saved run's config.json and of ``mira train --help``.
put_in_order(
    algorithms=(
        "masac",
        "mira-w",
        "maddpg",
        "coma",
        "maac",
        "vdn",
        "mambpo",
        "mira",
        "mira-literal",
        "mira-i",
        "mira-q",
        "masac-noise",
        "masac-oracle",
        "masac-rnn",
    ),
    groups=("masac", "mira", "maddpg", "vdn", "coma", "maac", "mambpo", "rnn"),
)
