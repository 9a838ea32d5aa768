"""Pictures of shimmylab results (matplotlib, Agg backend): one module per kind of picture."""
