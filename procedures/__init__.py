"""The test conductor's side: procedure API, test matrix, campaign, wear study (the console is `console/`)."""
