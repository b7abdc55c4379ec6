"""sim_plant."""
