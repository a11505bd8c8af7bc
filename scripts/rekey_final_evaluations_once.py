"""Re-key stored final evaluations from one code digest to another, where the digest changed and
what an evaluation gives did not (erl.experiments.evaluation_store.rekey_evaluations): the way the
digest is computed changed, or a digested file changed only where no evaluation runs (a config key
only training reads).

    python scripts/rekey_final_evaluations_once.py OLD NEW [DIR ...]    # DIR default: docs/results

Only a stored file whose key holds ``code_sha256 == OLD`` is touched: its key gets NEW, the file the
new key's name, and ``rekeyed_from`` records OLD; its report and ``computed_with`` stay as they are.
A key promises the code that computed its report, so use this only where the evaluations under OLD
and NEW are the same (read the change between them first).

While a sweep still runs from a worktree of the older code (scripts/background_sweeps.sh), re-key its
results too (pass the worktree's docs/results as well, or again after each collect): else collect
brings back its evaluations under OLD, beside this checkout's re-keyed copies, at every collect.
"""

from __future__ import annotations

import sys
from pathlib import Path

from erl.experiments.evaluation_store import rekey_evaluations

if __name__ == "__main__":
    if len(sys.argv) < 3 or any(len(d) != 64 for d in sys.argv[1:3]):
        sys.exit(__doc__)
    n = rekey_evaluations([Path(d) for d in sys.argv[3:]] or [Path("docs/results")], "code_sha256", *sys.argv[1:3])
    print(f"re-keyed {n} stored evaluations")
