"""The files of a run directory, named once: the audit writes them, the report, diagnostics, export and replay read
them, and the commands check them as outputs."""

STORE = "store.sqlite"  # every episode (rollout.store.ResultsStore) and the run's metadata
CELLS = "cells.csv"  # the matrix's counts table; the other kinds' tables are named by their kinds
SUMMARY = "summary.json"  # the summary of every counts table, and the run's provenance
DIAGNOSTICS = "diagnostics.json"  # the diagnostics' results (also in the summary's `diagnostics`)
REPORT = "report.md"
INDEX = "index.html"  # report.md rendered, with its figures
FIGURES_DIR = "figures"
