"""What users run, as library functions: run, sweep, train, evaluate, report."""
