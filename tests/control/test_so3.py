import numpy as np
from scipy.spatial.transform import Rotation

from crdagger.control.so3 import exp_so3, log_so3


def test_exp_log_match_scipy_including_near_pi():
    rng = np.random.default_rng(0)
    vecs = list(rng.normal(size=(200, 3)))
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    vecs += [axis * (np.pi - 1e-7), axis * 1e-9, np.zeros(3), axis * (np.pi - 1e-3)]
    for w in vecs:
        w = np.asarray(w)
        if np.linalg.norm(w) > np.pi:
            w = w / np.linalg.norm(w) * (np.linalg.norm(w) % np.pi)
        R = exp_so3(w)
        np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-10)
        np.testing.assert_allclose(log_so3(R), Rotation.from_matrix(R).as_rotvec(), atol=1e-6)
