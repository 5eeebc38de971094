"""Compare two `dump_state.py` files bit for bit (arrays only the second has are listed).
usage: python same_state.py OLD.npz NEW.npz"""
import sys

import numpy as np

a, b = np.load(sys.argv[1]), np.load(sys.argv[2])
bad = [k for k in a.files if k not in b.files or a[k].shape != b[k].shape or a[k].tobytes() != b[k].tobytes()]
extra = [k for k in b.files if k not in a.files]
print(("IDENTICAL" if not bad else "DIFFER " + ",".join(bad)), len(a.files), "arrays",
      ("(only in the second: " + ",".join(extra) + ")") if extra else "")
