"""Plots columns of a CSV against one column as a PNG (matplotlib, headless).

    python scripts/plot_csv.py FILE.csv XCOL YCOL[,YCOL...] OUT.png [TITLE]
"""
import csv
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

path, xcol, ycols, out = sys.argv[1:5]
title = sys.argv[5] if len(sys.argv) > 5 else path
rows = list(csv.DictReader(open(path)))
x = [float(r[xcol]) for r in rows]
fig, ax = plt.subplots(figsize=(7, 4.2), dpi=110)
for y in ycols.split(","):
    ax.plot(x, [float(r[y]) for r in rows], marker="o", label=y)
ax.set_xlabel(xcol)
ax.grid(alpha=0.3)
ax.legend()
ax.set_title(title)
fig.tight_layout()
fig.savefig(out)
print(out)
