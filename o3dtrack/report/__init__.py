"""What a run is judged and shown by: Table 3's metrics, plots, snapshots and text tables, and
the results pages, each headed by where its figures were measured."""
