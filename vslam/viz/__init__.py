"""What a user sees of a run: report.html built from the run folder, and the Rerun recording (optional extra [viz])."""
