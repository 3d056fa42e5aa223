"""One module per pipeline stage: pure numerical functions plus a thin Prefect task."""
