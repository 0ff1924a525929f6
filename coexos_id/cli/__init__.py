"""The ``coexos-id`` command line: one module per group of verbs (``main`` builds the parser)."""
