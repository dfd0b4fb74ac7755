"""results of a run: series, metrics, figures, export, report, goals, live monitor."""
