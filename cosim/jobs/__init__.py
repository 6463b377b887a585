"""What users run, as library functions (no argparse: the command adapters are in cosim.cli):
run, sweep, train (+ checkpoint), evaluate, report (+ figures, value), table; manifest and
progress are shared by run, sweep and train."""
