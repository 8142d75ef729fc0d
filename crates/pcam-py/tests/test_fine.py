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


def test_a_pair_far_from_its_origin_gets_the_same_pose_and_a_record_in_its_own_frame(
    default_result, source, target
):
    # Georeferenced coordinates: the search runs near the clouds, the record comes back.
    offset = np.array([4.5e5, 5.3e6, 120.0])
    far = pcam.register(source + offset, target + offset)
    assert far.reliable, far.reliability_reasons
    shift = np.eye(4)
    shift[:3, 3] = offset
    near_clouds = np.linalg.inv(shift) @ far.target_from_source @ shift
    np.testing.assert_allclose(near_clouds, default_result.target_from_source, atol=1e-6)
    # Open3D's information matrix in those coordinates: its rows for a target point q are
    # [-[q]x  I], so moving q by the offset c maps the near matrix by B = [[I, 0], [-[c]x, I]].
    c = offset
    skew = np.array([[0, -c[2], c[1]], [c[2], 0, -c[0]], [-c[1], c[0], 0]])
    b = np.eye(6)
    b[3:, :3] = -skew
    expected = b.T @ default_result.information_matrix @ b
    np.testing.assert_allclose(far.information_matrix, expected, rtol=1e-6, atol=1e-6 * np.abs(expected).max())
