"""Data sources that yield batches in the shared schema (see ``incom.batch``)."""
