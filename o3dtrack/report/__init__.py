"""What a run is judged and shown by: Table 3's metrics, plots, snapshots and text tables."""
