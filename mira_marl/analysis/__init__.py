"""Reading runs back: reports (``report``), crossplay against prey types and between
teams (``crossplay``, ``team_crossplay``), model-error diagnostics (``diagnostics``) and
statistics (``stats``)."""
