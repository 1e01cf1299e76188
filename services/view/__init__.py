"""``reflexnav view``: every key of a run, live in Rerun or saved to an .rrd file (services.view.viewer)."""
