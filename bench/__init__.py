"""The test engineer's side: theory tools, campaigns, instrument drivers, recorder,
analysis and reports."""
