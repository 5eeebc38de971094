"""The vocabulary the solver and the scene loaders share: scene specs (`scene`), the parameter
table (`params`), validation of interaction and collider dicts (`interactions`, `colliders`) and
`SceneError` (`errors`). It imports neither `csm_ros.solver` nor `csm_ros.scenes`, so both import it
and not each other. Pure Python + NumPy."""
