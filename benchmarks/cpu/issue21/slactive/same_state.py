"""Whether two `final_state.py` outputs hold the same arrays, byte for byte. usage: python same_state.py A.npz B.npz"""
import sys, numpy as np
a, b = np.load(sys.argv[1]), np.load(sys.argv[2])
bad = [k for k in a.files if k not in b.files or a[k].shape != b[k].shape or a[k].tobytes() != b[k].tobytes()]
print(sys.argv[2].split('/')[-1], "IDENTICAL" if not bad else f"DIFFER {bad}", len(a.files), "arrays")
