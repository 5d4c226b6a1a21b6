"""Many runs: sweeps (``sweep``, its Ray backend ``sweep_ray``), the paper's profiles
(``profiles``) and cost estimates (``estimate``)."""
