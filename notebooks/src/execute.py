"""Execute notebooks in place, keeping their outputs (python notebooks/src/execute.py NB [NB ...]).

Environment variables set here reach the kernel, so `DIPJAX_SIZE=paper python notebooks/src/execute.py ...`
runs a notebook at the paper's size."""
import pathlib
import sys
import time

import nbclient
import nbformat

for name in sys.argv[1:]:
    path = pathlib.Path(name)
    nb = nbformat.read(path, as_version=4)
    t0 = time.perf_counter()
    nbclient.NotebookClient(nb, timeout=None, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}}).execute()
    nbformat.write(nb, path)
    print(f"{path}: executed in {time.perf_counter() - t0:.0f} s")
