"""The fine stage through Python: the information matrix and covariance as numpy arrays, the
same figures as the record, and ``fine=False`` turning the stage off (the bundled model on the
demo pair, the default pipeline)."""

import numpy as np
import pytest

import pcam
from conftest import GT


@pytest.fixture(scope="module")
def default_result(source, target):
    return pcam.register(source, target)


def test_information_matrix_is_a_numpy_array_as_in_the_record(default_result, source):
    r = default_result
    fine = r.to_dict()["fine"]
    assert fine is not None and fine["applied"], fine
    info = r.information_matrix
    assert isinstance(info, np.ndarray) and info.shape == (6, 6) and info.dtype == np.float64
    np.testing.assert_array_equal(info, np.array(fine["information_matrix"]))
    np.testing.assert_array_equal(info, info.T)
    # Open3D's layout: the translation block is the number of correspondences times I, and they
    # are the input's inliers at the fine fitness distance.
    inliers = round(fine["fitness"] * len(source))
    np.testing.assert_allclose(info[3:, 3:], inliers * np.eye(3), rtol=0, atol=0.5)
    assert np.linalg.eigvalsh(info).min() > 0


def test_covariance_and_standard_deviations(default_result):
    r = default_result
    fine = r.to_dict()["fine"]
    cov = r.covariance
    assert cov.shape == (6, 6)
    np.testing.assert_allclose(cov, cov.T, rtol=1e-12, atol=0)
    assert np.linalg.eigvalsh(cov).min() > 0
    np.testing.assert_allclose(
        np.degrees(np.sqrt(np.diag(cov)[:3])), fine["rotation_std_deg"], rtol=1e-9
    )
    # The pose is close to the ground truth: within a few hundred standard deviations (the
    # figure is the residuals' noise only, known to be optimistic; see docs/uncertainty.md).
    gt = np.loadtxt(GT).reshape(4, 4)
    err = np.abs(r.target_from_source[:3, 3] - gt[:3, 3])
    assert np.all(err < 1e-3), err
    assert all(0 < s < 1e-3 for s in fine["translation_std"]), fine["translation_std"]


def test_fine_off_leaves_the_coarse_pose_and_no_matrix(source, target, default_result):
    r = pcam.register(source, target, fine=False)
    assert r.information_matrix is None and r.covariance is None
    assert r.to_dict()["fine"] is None
    assert {a["name"]: a for a in r.to_dict()["applied"]}["fine"]["value"] is False
    # The exact PCAM path never runs it.
    e = pcam.register(source, target, rotation_search="none", refine="none", units="metric")
    assert e.to_dict()["fine"] is None
