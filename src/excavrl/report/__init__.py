"""The report of a run: statistics (`stats`), the paper's tables (`tables`), figures
(`figures`), and `report.write_report(out_dir)`, which turns `<out_dir>/results.json` into
them, checks the paper's claims and writes report.md and report.html. Pure functions of
results.json: nothing here runs a simulation. `python -m excavrl.report OUT_DIR` writes
a run's report again.
"""
