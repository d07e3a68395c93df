"""The offline state-graph dataset: its schema, its builder, and its reader."""
