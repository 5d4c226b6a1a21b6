"""The layer every other one builds on: stacked networks (``nn``), the world-model
networks (``models``), the replay buffers (``buffers``) and the leaf utilities (errors,
defaults, option parsing, optional extras, provenance, input validation)."""
