"""CT import, segmentation, registration and planning from Python, with pydicom and
pynrrd as independent readers of what the imaging crate writes."""

import json
from pathlib import Path

import nrrd
import numpy as np
import pydicom
import pytest

import ctbot


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> tuple[Path, np.ndarray]:
    d = tmp_path_factory.mktemp("ct")
    affine = ctbot.write_synthetic_ct(d, spacing_mm=2.5)
    return d, affine


def test_pydicom_reads_the_series_like_load_ct(synthetic):
    d, affine = synthetic
    files = sorted((d / "series").glob("*.dcm"))
    slices = [pydicom.dcmread(f) for f in files]
    assert all(s.Modality == "CT" for s in slices)
    assert len({s.SeriesInstanceUID for s in slices}) == 1
    slices.sort(key=lambda s: float(s.ImagePositionPatient[2]))
    hu_pydicom = np.stack(
        [s.pixel_array * float(s.RescaleSlope) + float(s.RescaleIntercept) for s in slices]
    )
    hu, aff = ctbot.load_ct(d / "series")
    assert hu.shape == hu_pydicom.shape
    np.testing.assert_array_equal(hu, hu_pydicom.astype(np.float32))
    np.testing.assert_allclose(aff, affine, atol=1e-6)
    # The affine puts voxel (0, 0, 0) at the first slice's ImagePositionPatient.
    np.testing.assert_allclose(aff[:3, 3], [float(v) for v in slices[0].ImagePositionPatient], atol=1e-6)
    # Lung voxels where the phantom's right lung is (LPS mm -> voxel).
    ijk = np.linalg.solve(aff, [-85.0, 0.0, 550.0, 1.0])[:3].round().astype(int)
    assert hu[ijk[2], ijk[1], ijk[0]] < -600


def test_pynrrd_reads_the_volume_and_its_geometry(synthetic):
    d, affine = synthetic
    data, header = nrrd.read(str(d / "ct.nrrd"))
    assert header["space"] == "left-posterior-superior"
    np.testing.assert_allclose(header["space origin"], affine[:3, 3], atol=1e-6)
    np.testing.assert_allclose(header["space directions"], affine[:3, :3].T, atol=1e-6)
    hu, _ = ctbot.load_ct(d / "ct.nrrd")
    # pynrrd gives [i, j, k] (Fortran order); ctbot gives [k, j, i].
    np.testing.assert_array_equal(np.transpose(data, (2, 1, 0)), hu)


def test_segment_and_plan(synthetic):
    d, _ = synthetic
    s = ctbot.segment(d / "ct.nrrd")
    assert s["body"].dtype == np.uint8 and s["body"].shape == s["lungs"].shape
    assert s["lungs"].sum() > 0 and s["bone"].sum() > 0
    assert s["fov"]["cut_slices"] > 0
    r = ctbot.plan(d / "ct.nrrd", [-85.0, -30.0, 570.0], k=2)
    assert r["nominal"] is True
    assert set(r["rejected"]) >= {"too_deep", "bone_in_the_way", "out_of_reach", "robot_collides"}
    for p in r["plans"]:
        assert len(p["q"]) == 7 and abs(np.linalg.norm(p["direction"]) - 1.0) < 1e-9
    with pytest.raises(ctbot.ImagingError, match="outside the body"):
        ctbot.plan(d / "ct.nrrd", [0.0, -150.0, 400.0])
    with pytest.raises(ctbot.ImagingError):
        ctbot.load_ct(d / "missing.nrrd")


def test_register_points_recovers_a_transform():
    rng = np.random.default_rng(3)
    img = rng.uniform(-100, 100, (6, 3))
    c, s = np.cos(0.3), np.sin(0.3)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    t = np.array([0.1, -0.2, 0.5])
    robot = img @ rot.T * 1e-3 + t
    r = ctbot.register_points(robot, img)
    np.testing.assert_allclose(r["rotation"], rot, atol=1e-9)
    np.testing.assert_allclose(r["translation"], t, atol=1e-9)
    assert r["fre_mm"] < 1e-6
    with pytest.raises(ctbot.ImagingError, match="at least 3"):
        ctbot.register_points(robot[:2], img[:2])
    with pytest.raises(ctbot.InvalidInputError):
        ctbot.register_points(np.zeros((4, 2)), np.zeros((4, 2)))
