"""Clinical segmentations from independent writers in `ctbot plan`: a DICOM SEG written by
highdicom (BINARY and FRACTIONAL), a DICOM RTSTRUCT written by hand with pydicom (contours
from skimage), and 3D Slicer `.seg.nrrd` files written with pynrrd (one layer, and two
layers of overlapping segments). Segments are chosen by name, never by position: the
segment the tests ask for is never the first one in the file, and in the two-layer file it
shares its label value with the first segment. Each generator is checked with an
independent reader (pydicom decodes the SEG frames and rasterises the RTSTRUCT contours;
nrrd.read reads the Slicer header) before any plan relies on it."""

import copy
import datetime
import json
import os
import subprocess
from dataclasses import dataclass
from pathlib import Path

import highdicom as hd
import nrrd
import numpy as np
import pydicom
import pytest
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.sequence import Sequence
from pydicom.sr.codedict import codes
from pydicom.uid import ExplicitVRLittleEndian, generate_uid
from scipy import ndimage
from skimage import measure

import ctbot
from test_sim_session import REPO, ctbot_binary

SPACING = 2.5
NODULE = np.array([-85.0, -30.0, 570.0])
NODULE_R = 5.0
VESSEL_R = 4.0
WALL_R = 6.0
DECOY_R = 6.0
# The organ-at-risk plans aim at a point of the right lung with a wide cone of feasible
# directions (the nodule's is 6 deg wide: a 4 mm vessel on its best path blocks them all).
PLAN_TARGET = np.array([-95.0, -45.0, 600.0])
# The opposite (left) lung, mirrored from the target: no path to a right-lung target comes near.
DECOY = np.array([95.0, -45.0, 600.0])

SEG_STORAGE = "1.2.840.10008.5.1.4.1.1.66.4"
RTSTRUCT_STORAGE = "1.2.840.10008.5.1.4.1.1.481.3"

# Tolerances (2.5 mm voxels).
# VOXEL_TOL: between the distance this module computes exactly (needle centre line to the
# mask's voxel centres) and the one the planner measures. A planner may measure to voxel
# faces instead of centres, or walk the line in steps of half a voxel; either moves the
# distance by at most half a voxel along an axis.
VOXEL_TOL = 0.5 * SPACING
# SPHERE_TOL: between the analytic sphere and its voxels. The mask holds the voxel centres
# within VESSEL_R of the centre c. Every point lies within half a voxel diagonal (rho) of a
# voxel centre, so the point c + (VESSEL_R - rho) u toward the line has a mask voxel within
# rho of it, and that voxel is at most 2 rho = one voxel diagonal closer to the line than
# the sphere's surface. A plan that keeps its tube out of the voxels may therefore pass
# up to one voxel diagonal inside the analytic sphere's tube, never more.
SPHERE_TOL = np.sqrt(3.0) * SPACING


# --------------------------------------------------------------------------------------
# The CT and masks on its grid
# --------------------------------------------------------------------------------------


@dataclass
class Ct:
    dir: Path
    series: Path
    affine: np.ndarray  # voxel (i, j, k, 1) -> LPS mm
    datasets: list  # pydicom datasets sorted by ImagePositionPatient z
    shape: tuple  # (k, j, i)


def read_ct_datasets(series: Path) -> list:
    """The CT slices (pydicom), sorted by ImagePositionPatient z."""
    slices = [pydicom.dcmread(f) for f in sorted(series.glob("*.dcm"))]
    slices.sort(key=lambda s: float(s.ImagePositionPatient[2]))
    return slices


def lps_of_voxels(affine: np.ndarray, kji: np.ndarray) -> np.ndarray:
    """LPS mm of voxel indices given as rows (k, j, i)."""
    ijk = np.asarray(kji, dtype=float)[:, ::-1]
    return ijk @ affine[:3, :3].T + affine[:3, 3]


def mask_points(mask: np.ndarray, affine: np.ndarray) -> np.ndarray:
    """LPS mm of the centres of a mask's voxels."""
    return lps_of_voxels(affine, np.argwhere(mask))


def sphere_mask(affine: np.ndarray, shape: tuple, centre, radius: float) -> np.ndarray:
    """Voxels (shape [k, j, i]) whose centres are within `radius` mm of `centre` (LPS)."""
    centre = np.asarray(centre, dtype=float)
    ijk_c = np.linalg.solve(affine, [*centre, 1.0])[:3]
    step = np.linalg.norm(affine[:3, :3], axis=0)  # mm per i, j, k
    half = np.ceil(radius / step).astype(int) + 1
    lo = np.maximum(np.floor(ijk_c).astype(int) - half, 0)
    hi = np.minimum(np.ceil(ijk_c).astype(int) + half + 1, np.array(shape[::-1]))
    kk, jj, ii = np.meshgrid(*[np.arange(lo[a], hi[a]) for a in (2, 1, 0)], indexing="ij")
    kji = np.stack([kk.ravel(), jj.ravel(), ii.ravel()], 1)
    inside = np.linalg.norm(lps_of_voxels(affine, kji) - centre, axis=1) <= radius
    m = np.zeros(shape, dtype=bool)
    m[tuple(kji[inside].T)] = True
    return m


def segment_distance(a, b, pts) -> np.ndarray:
    """Distances (mm) from points (rows) to the segment a-b."""
    a, b, pts = np.asarray(a, float), np.asarray(b, float), np.atleast_2d(np.asarray(pts, float))
    ab = b - a
    t = np.clip((pts - a) @ ab / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(pts - (a + t[:, None] * ab), axis=1)


def soft_mask(mask: np.ndarray) -> np.ndarray:
    """A smoothed (fractional) version of a boolean mask, values in [0, 1]: 0.6..1 inside
    (rising over two voxels from the boundary), 0.4 and 0.2 on the first two voxel shells
    outside, 0 beyond. Any threshold in (0.4, 0.6), 0.5 in particular, gives the mask back."""
    inside = ndimage.distance_transform_edt(mask)  # voxels to the nearest outside voxel
    outside = ndimage.distance_transform_edt(~mask)  # voxels to the nearest inside voxel
    f_in = 0.6 + 0.4 * np.clip((inside - 1.0) / 2.0, 0.0, 1.0)
    f_out = 0.4 * np.clip(1.0 - (outside - 1.0) / 2.0, 0.0, 1.0)
    return np.where(mask, f_in, f_out).astype(np.float32)


def with_type2_attributes(datasets: list, frame_of_reference_uid: str | None = None) -> list:
    """Copies of the CT datasets with the Patient/Study type-2 attributes highdicom reads
    (a clinical CT has them; the synthetic one leaves them out), optionally on another
    frame of reference. Pixel data is dropped: highdicom needs only the metadata."""
    out = []
    for ds in datasets:
        d = copy.deepcopy(ds)
        if "PixelData" in d:
            del d.PixelData
        for kw in ("PatientBirthDate", "PatientSex", "AccessionNumber", "StudyID", "StudyDate",
                   "StudyTime", "ReferringPhysicianName"):
            if kw not in d:
                setattr(d, kw, "")
        if frame_of_reference_uid is not None:
            d.FrameOfReferenceUID = frame_of_reference_uid
        out.append(d)
    return out


# --------------------------------------------------------------------------------------
# Generators: one per independent writer
# --------------------------------------------------------------------------------------

SEGMENT_CODES = {
    "Vessel": (codes.SCT.AnatomicalStructure, codes.SCT.BloodVessel),
    "VesselWall": (codes.SCT.AnatomicalStructure, codes.SCT.BloodVessel),
    "Nodule": (codes.SCT.MorphologicallyAbnormalStructure, codes.SCT.Nodule),
}


def write_dicom_seg(path: Path, ct_datasets: list, masks: dict, fractional: bool = False,
                    frame_of_reference_uid: str | None = None) -> Path:
    """A DICOM SEG written by highdicom (hd.seg.Segmentation) on the CT series: one segment
    per entry of `masks` (name -> boolean [k, j, i] on the CT grid), segment numbers
    1.. in the dict's order. BINARY (1-bit packed frames) or FRACTIONAL (PROBABILITY,
    8-bit, MaximumFractionalValue 255, the masks smoothed by `soft_mask`). Empty frames
    are omitted (highdicom's default), so frames do not map to slices by index."""
    sources = with_type2_attributes(ct_datasets, frame_of_reference_uid)
    stack = np.stack([masks[n] for n in masks], axis=-1)  # (frames=k, rows=j, cols=i, segments)
    if fractional:
        stack = np.stack([soft_mask(masks[n]) for n in masks], axis=-1)
    else:
        stack = stack.astype(np.uint8)
    descriptions = []
    for number, name in enumerate(masks, start=1):
        category, kind = SEGMENT_CODES.get(name, (codes.SCT.Tissue, codes.SCT.Tissue))
        descriptions.append(hd.seg.SegmentDescription(
            segment_number=number,
            segment_label=name,
            segmented_property_category=category,
            segmented_property_type=kind,
            algorithm_type=hd.seg.SegmentAlgorithmTypeValues.MANUAL,
        ))
    seg = hd.seg.Segmentation(
        source_images=sources,
        pixel_array=stack,
        segmentation_type=(hd.seg.SegmentationTypeValues.FRACTIONAL if fractional
                           else hd.seg.SegmentationTypeValues.BINARY),
        segment_descriptions=descriptions,
        series_instance_uid=hd.UID(),
        series_number=100,
        sop_instance_uid=hd.UID(),
        instance_number=1,
        manufacturer="ctbot tests",
        manufacturer_model_name="test_segmentations",
        software_versions=hd.__version__,
        device_serial_number="1",
        fractional_type=hd.seg.SegmentationFractionalTypeValues.PROBABILITY,
        max_fractional_value=255,
    )
    seg.save_as(path)
    return path


def write_rtstruct(path: Path, ct_datasets: list, affine: np.ndarray, masks: dict,
                   frame_of_reference_uid: str | None = None) -> Path:
    """A DICOM RTSTRUCT written by hand with pydicom: one ROI per entry of `masks`, with
    CLOSED_PLANAR contours per slice in LPS mm (skimage.measure.find_contours at 0.5 on each
    slice, through the affine; the closing point is implicit, as DICOM specifies: the
    repeated first point that find_contours returns is dropped). ROI numbers are not 1..n
    and ROIContourSequence lists the ROIs in the reverse order of StructureSetROISequence,
    so a reader must join them by ReferencedROINumber."""
    ref = ct_datasets[0]
    for_uid = frame_of_reference_uid or ref.FrameOfReferenceUID
    now = datetime.datetime.now()

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = RTSTRUCT_STORAGE
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = RTSTRUCT_STORAGE
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = "RTSTRUCT"
    ds.Manufacturer = "ctbot tests"
    ds.PatientName = ref.PatientName
    ds.PatientID = ref.PatientID
    ds.PatientBirthDate = ""
    ds.PatientSex = ""
    ds.StudyInstanceUID = ref.StudyInstanceUID
    ds.StudyDate = ""
    ds.StudyTime = ""
    ds.StudyID = ""
    ds.AccessionNumber = ""
    ds.ReferringPhysicianName = ""
    ds.SeriesInstanceUID = generate_uid()
    ds.SeriesNumber = 200
    ds.InstanceNumber = 1
    ds.StructureSetLabel = "ctbot test"
    ds.StructureSetDate = now.strftime("%Y%m%d")
    ds.StructureSetTime = now.strftime("%H%M%S")

    contour_images = []
    for s in ct_datasets:
        item = Dataset()
        item.ReferencedSOPClassUID = s.SOPClassUID
        item.ReferencedSOPInstanceUID = s.SOPInstanceUID
        contour_images.append(item)
    series_item = Dataset()
    series_item.SeriesInstanceUID = ref.SeriesInstanceUID
    series_item.ContourImageSequence = Sequence(contour_images)
    study_item = Dataset()
    study_item.ReferencedSOPClassUID = "1.2.840.10008.3.1.2.3.1"  # Detached Study Management (retired, as writers still use)
    study_item.ReferencedSOPInstanceUID = ref.StudyInstanceUID
    study_item.RTReferencedSeriesSequence = Sequence([series_item])
    for_item = Dataset()
    for_item.FrameOfReferenceUID = for_uid
    for_item.RTReferencedStudySequence = Sequence([study_item])
    ds.ReferencedFrameOfReferenceSequence = Sequence([for_item])

    numbers = {name: 3 + 4 * n for n, name in enumerate(masks)}  # 3, 7, 11, ...
    rois, roi_contours, observations = [], [], []
    for n, (name, mask) in enumerate(masks.items()):
        roi = Dataset()
        roi.ROINumber = numbers[name]
        roi.ReferencedFrameOfReferenceUID = for_uid
        roi.ROIName = name
        roi.ROIGenerationAlgorithm = "MANUAL"
        rois.append(roi)

        contours = []
        for k in np.flatnonzero(mask.any(axis=(1, 2))):
            padded = np.pad(mask[k].astype(float), 1)
            for c in measure.find_contours(padded, 0.5):
                c = c - 1.0  # (row j, col i) on the slice, without the padding
                if np.allclose(c[0], c[-1]):
                    c = c[:-1]
                kji = np.column_stack([np.full(len(c), float(k)), c[:, 0], c[:, 1]])
                xyz = lps_of_voxels(affine, kji)
                item = Dataset()
                img = Dataset()
                img.ReferencedSOPClassUID = ct_datasets[k].SOPClassUID
                img.ReferencedSOPInstanceUID = ct_datasets[k].SOPInstanceUID
                item.ContourImageSequence = Sequence([img])
                item.ContourGeometricType = "CLOSED_PLANAR"
                item.NumberOfContourPoints = len(xyz)
                item.ContourNumber = len(contours) + 1
                item.ContourData = [f"{v:.4f}" for v in xyz.ravel()]
                contours.append(item)
        rc = Dataset()
        rc.ROIDisplayColor = [[255, 0, 0], [0, 128, 255], [0, 200, 0]][n % 3]
        rc.ReferencedROINumber = numbers[name]
        rc.ContourSequence = Sequence(contours)
        roi_contours.append(rc)

        obs = Dataset()
        obs.ObservationNumber = n + 1
        obs.ReferencedROINumber = numbers[name]
        obs.RTROIInterpretedType = "ORGAN" if name != "Nodule" else "GTV"
        obs.ROIInterpreter = ""
        observations.append(obs)

    ds.StructureSetROISequence = Sequence(rois)
    ds.ROIContourSequence = Sequence(roi_contours[::-1])
    ds.RTROIObservationsSequence = Sequence(observations)
    ds.save_as(path, enforce_file_format=True)
    return path


SLICER_COLORS = [(0.5, 0.68, 0.5), (0.85, 0.4, 0.3), (0.9, 0.85, 0.4), (0.4, 0.6, 0.85)]


def two_layers(masks: dict) -> list:
    """Slicer's layer assignment: each segment into the first layer where it overlaps no
    other; at least two layers (the last segment moves to its own if all fit in one)."""
    layers: list[list[str]] = []
    for name in masks:
        for layer in layers:
            if not any((masks[name] & masks[o]).any() for o in layer):
                layer.append(name)
                break
        else:
            layers.append([name])
    if len(layers) == 1 and len(layers[0]) > 1:
        layers.append([layers[0].pop()])
    return layers


def write_slicer_seg_nrrd(path: Path, affine: np.ndarray, masks: dict,
                          layers: list | None = None, crop: bool = False) -> Path:
    """A 3D Slicer segmentation (`.seg.nrrd`) written with pynrrd. `layers` None: one
    label map (3D, label values 1.. in the dict's order; segments must not overlap).
    Otherwise a 4D file, first axis the layer ("space directions" none for it, kinds
    "list domain domain domain"), label values 1.. within each layer. `crop`: the volume is
    cut to the segments' bounding box like Slicer's CropToMinimumExtent (space origin at
    the box's first voxel, Segmentation_ReferenceImageExtentOffset its index on the CT grid,
    Segment extents in the file's own indices)."""
    names = list(masks)
    if layers is None:
        layers = [names]
    assert sorted(n for layer in layers for n in layer) == sorted(names)
    shape_kji = next(iter(masks.values())).shape
    lo = np.zeros(3, dtype=int)  # (i, j, k)
    hi = np.array(shape_kji[::-1]) - 1
    if crop:
        any_mask = np.logical_or.reduce([masks[n] for n in names])
        kji = np.argwhere(any_mask)
        lo = np.maximum(kji.min(0)[::-1] - 2, 0)
        hi = np.minimum(kji.max(0)[::-1] + 2, np.array(shape_kji[::-1]) - 1)
    sl = tuple(slice(lo[a], hi[a] + 1) for a in (2, 1, 0))  # on [k, j, i]

    volumes = []
    header: dict = {}
    index = 0
    for layer_no, layer in enumerate(layers):
        vol = np.zeros([hi[a] - lo[a] + 1 for a in (2, 1, 0)], dtype=np.uint8)
        for value, name in enumerate(layer, start=1):
            m = masks[name][sl]
            assert not (vol[m] != 0).any(), f"{name} overlaps another segment of layer {layer_no}"
            vol[m] = value
        volumes.append(vol)
    # Segment keys in the dict's order (Segment0 is the first mask given).
    for name in names:
        layer_no = next(n for n, layer in enumerate(layers) if name in layer)
        value = layers[layer_no].index(name) + 1
        kji = np.argwhere(masks[name][sl])
        e_lo, e_hi = kji.min(0)[::-1], kji.max(0)[::-1]  # (i, j, k) in the file
        p = f"Segment{index}_"
        header[p + "Color"] = " ".join(f"{c:g}" for c in SLICER_COLORS[index % len(SLICER_COLORS)])
        header[p + "ColorAutoGenerated"] = "0"
        header[p + "Extent"] = " ".join(f"{e_lo[a]} {e_hi[a]}" for a in range(3))
        header[p + "ID"] = f"Segment_{index + 1}"
        header[p + "LabelValue"] = str(value)
        header[p + "Layer"] = str(layer_no)
        header[p + "Name"] = name
        header[p + "NameAutoGenerated"] = "0"
        header[p + "Tags"] = "Segmentation.Status:inprogress|"
        index += 1
    header["Segmentation_ContainedRepresentationNames"] = "Binary labelmap|"
    header["Segmentation_ConversionParameters"] = ""
    header["Segmentation_MasterRepresentation"] = "Binary labelmap"
    header["Segmentation_ReferenceImageExtentOffset"] = " ".join(str(v) for v in lo)

    origin = affine[:3, :3] @ lo + affine[:3, 3]
    dirs = affine[:3, :3].T  # rows: the i, j, k steps in LPS mm
    header["space"] = "left-posterior-superior"
    header["space origin"] = origin
    if len(volumes) == 1:
        data = np.transpose(volumes[0], (2, 1, 0))  # pynrrd: [i, j, k]
        header["space directions"] = dirs
        header["kinds"] = ["domain", "domain", "domain"]
    else:
        data = np.transpose(np.stack(volumes), (0, 3, 2, 1))  # [layer, i, j, k]
        header["space directions"] = np.vstack([np.full(3, np.nan), dirs])
        header["kinds"] = ["list", "domain", "domain", "domain"]
    header["encoding"] = "gzip"
    nrrd.write(str(path), data, header)
    return path


# --------------------------------------------------------------------------------------
# Independent readers (the checks of the generators)
# --------------------------------------------------------------------------------------


def slice_index(affine: np.ndarray, position) -> int:
    ijk = np.linalg.solve(affine, [*map(float, position), 1.0])[:3]
    assert abs(ijk[0]) < 1e-3 and abs(ijk[1]) < 1e-3, position
    k = int(round(ijk[2]))
    assert abs(ijk[2] - k) < 1e-3, position
    return k


def read_seg_with_pydicom(path: Path, affine: np.ndarray, shape: tuple) -> dict:
    """SEG -> {SegmentLabel: float array [k, j, i] (fractions, 1.0 for BINARY)}, decoded
    frame by frame from the per-frame functional groups."""
    ds = pydicom.dcmread(path)
    assert ds.SOPClassUID == SEG_STORAGE
    labels = {int(s.SegmentNumber): s.SegmentLabel for s in ds.SegmentSequence}
    scale = float(ds.MaximumFractionalValue) if ds.SegmentationType == "FRACTIONAL" else 1.0
    frames = ds.pixel_array.reshape(int(ds.NumberOfFrames), ds.Rows, ds.Columns)
    out = {name: np.zeros(shape, dtype=float) for name in labels.values()}
    for f, fg in enumerate(ds.PerFrameFunctionalGroupsSequence):
        number = int(fg.SegmentIdentificationSequence[0].ReferencedSegmentNumber)
        k = slice_index(affine, fg.PlanePositionSequence[0].ImagePositionPatient)
        out[labels[number]][k] = frames[f] / scale
    return out


def read_rtstruct_with_pydicom(path: Path, affine: np.ndarray, shape: tuple, ct_datasets: list) -> dict:
    """RTSTRUCT -> {ROIName: boolean [k, j, i]}: the voxel centres inside each contour."""
    ds = pydicom.dcmread(path)
    assert ds.SOPClassUID == RTSTRUCT_STORAGE
    names = {int(r.ROINumber): r.ROIName for r in ds.StructureSetROISequence}
    inv = np.linalg.inv(affine)
    jj, ii = np.mgrid[0:shape[1], 0:shape[2]]
    centres = np.column_stack([jj.ravel(), ii.ravel()]).astype(float)
    out = {}
    for rc in ds.ROIContourSequence:
        m = np.zeros(shape, dtype=bool)
        for c in rc.ContourSequence:
            assert c.ContourGeometricType == "CLOSED_PLANAR"
            xyz = np.asarray(c.ContourData, dtype=float).reshape(-1, 3)
            assert len(xyz) == int(c.NumberOfContourPoints)
            ijk = xyz @ inv[:3, :3].T + inv[:3, 3]
            k = int(round(ijk[0, 2]))
            np.testing.assert_allclose(ijk[:, 2], k, atol=1e-3)  # planar, on a slice
            assert c.ContourImageSequence[0].ReferencedSOPInstanceUID == ct_datasets[k].SOPInstanceUID
            inside = measure.points_in_poly(centres, ijk[:, [1, 0]]).reshape(shape[1:])
            m[k] ^= inside  # even-odd: nested contours would be holes
        out[names[int(rc.ReferencedROINumber)]] = m
    return out


def read_slicer_seg_with_pynrrd(path: Path, affine: np.ndarray, shape: tuple) -> dict:
    """.seg.nrrd -> {SegmentN_Name: boolean [k, j, i] on the CT grid}, by layer and label value."""
    data, h = nrrd.read(str(path))
    assert h["space"] == "left-posterior-superior"
    dirs = np.asarray(h["space directions"], dtype=float)
    if data.ndim == 4:
        assert np.isnan(dirs[0]).all() and h["kinds"][0] == "list"
        dirs = dirs[1:]
        layers = np.transpose(data, (0, 3, 2, 1))  # [layer, k, j, i]
    else:
        layers = np.transpose(data, (2, 1, 0))[None]
    np.testing.assert_allclose(dirs, affine[:3, :3].T, atol=1e-9)
    offset = np.array([int(v) for v in h["Segmentation_ReferenceImageExtentOffset"].split()])
    np.testing.assert_allclose(h["space origin"], affine[:3, :3] @ offset + affine[:3, 3], atol=1e-9)
    out = {}
    n = 0
    while f"Segment{n}_ID" in h:
        p = f"Segment{n}_"
        layer, value = int(h[p + "Layer"]), int(h[p + "LabelValue"])
        local = layers[layer] == value
        ext = [int(v) for v in h[p + "Extent"].split()]  # i0 i1 j0 j1 k0 k1 in the file
        kji = np.argwhere(local)
        assert list(kji.min(0)[::-1]) == ext[0::2] and list(kji.max(0)[::-1]) == ext[1::2]
        m = np.zeros(shape, dtype=bool)
        i0, j0, k0 = offset
        m[k0:k0 + local.shape[0], j0:j0 + local.shape[1], i0:i0 + local.shape[2]] = local
        out[h[p + "Name"]] = m
        n += 1
    return out


# --------------------------------------------------------------------------------------
# The formats under test
# --------------------------------------------------------------------------------------

FORMATS = ["seg-binary", "seg-fractional", "rtstruct", "seg.nrrd-3d", "seg.nrrd-4d"]


def write_format(fmt: str, d: Path, ct: Ct, masks: dict, stem: str = "oar") -> Path:
    d.mkdir(parents=True, exist_ok=True)
    if fmt == "seg-binary":
        return write_dicom_seg(d / f"{stem}-seg.dcm", ct.datasets, masks)
    if fmt == "seg-fractional":
        return write_dicom_seg(d / f"{stem}-fractional.dcm", ct.datasets, masks, fractional=True)
    if fmt == "rtstruct":
        return write_rtstruct(d / f"{stem}-rtstruct.dcm", ct.datasets, ct.affine, masks)
    if fmt == "seg.nrrd-3d":
        return write_slicer_seg_nrrd(d / f"{stem}.seg.nrrd", ct.affine, masks)
    if fmt == "seg.nrrd-4d":
        return write_slicer_seg_nrrd(d / f"{stem}-layers.seg.nrrd", ct.affine, masks,
                                     layers=two_layers(masks), crop=True)
    raise ValueError(fmt)


def format_masks(fmt: str, ct: Ct, masks: dict) -> dict:
    """The segments written for a format: the two-layer Slicer file adds "VesselWall" (a
    larger sphere about the Vessel, overlapping it) in layer 0 beside Decoy, so Vessel is
    alone in layer 1 with label value 1, the same value as Decoy's."""
    if fmt == "seg.nrrd-4d" and "Vessel" in masks:
        centre = mask_points(masks["Vessel"], ct.affine).mean(0)
        out = {k: v for k, v in masks.items() if k != "Vessel"}
        out["VesselWall"] = sphere_mask(ct.affine, ct.shape, centre, WALL_R)
        out["Vessel"] = masks["Vessel"]
        return out
    return masks


def read_format(fmt: str, path: Path, ct: Ct) -> dict:
    """Name -> boolean mask, through the independent reader of the format."""
    if fmt.startswith("seg-"):
        return {k: v >= 0.5 for k, v in read_seg_with_pydicom(path, ct.affine, ct.shape).items()}
    if fmt == "rtstruct":
        return read_rtstruct_with_pydicom(path, ct.affine, ct.shape, ct.datasets)
    return read_slicer_seg_with_pynrrd(path, ct.affine, ct.shape)


# --------------------------------------------------------------------------------------
# ctbot plan
# --------------------------------------------------------------------------------------


def run_plan(*args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "RUST_BACKTRACE"}
    return subprocess.run([str(ctbot_binary()), "plan", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=600)


def plan_json(ct: Ct, out: Path, *args: str) -> dict:
    r = run_plan("--ct", str(ct.series), *args, "--json", str(out), "--quiet")
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["plans"], res
    for p in res["plans"]:
        a, b = np.asarray(p["entry_lps_mm"]), np.asarray(p["target_lps_mm"])
        np.testing.assert_allclose(p["direction"], (b - a) / np.linalg.norm(b - a), atol=1e-6)
        assert p["depth_mm"] == pytest.approx(np.linalg.norm(b - a), abs=1e-6)
    return res


def user_organs(res: dict) -> list[str]:
    """The organs at risk that came from files (the planner adds the ones it finds in the CT)."""
    return [o["name"] for o in res["organs_at_risk"] if not o["automatic"]]


def target_arg(p) -> str:
    return "--target=" + ",".join(f"{v:.6f}" for v in p)


def error_line(stderr: str, *parts: str) -> str | None:
    """The stderr line that holds every part (the one-line message), or None."""
    for line in stderr.splitlines():
        if all(p in line for p in parts):
            return line
    return None


# --------------------------------------------------------------------------------------
# Fixtures
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ct(tmp_path_factory) -> Ct:
    d = tmp_path_factory.mktemp("segct")
    affine = ctbot.write_synthetic_ct(d, spacing_mm=SPACING)
    datasets = read_ct_datasets(d / "series")
    shape = (len(datasets), int(datasets[0].Rows), int(datasets[0].Columns))
    return Ct(dir=d, series=d / "series", affine=np.asarray(affine), datasets=datasets, shape=shape)


@pytest.fixture(scope="module")
def static_masks(ct) -> dict:
    """Masks that need no plan (for the generator checks): Decoy first, Vessel second."""
    return {
        "Decoy": sphere_mask(ct.affine, ct.shape, DECOY, DECOY_R),
        "Vessel": sphere_mask(ct.affine, ct.shape, [-62.0, -64.0, 585.0], VESSEL_R),
    }


@pytest.fixture(scope="module")
def free_plan(ct, tmp_path_factory) -> dict:
    """The plans to PLAN_TARGET without organs at risk."""
    return plan_json(ct, tmp_path_factory.mktemp("free") / "plan.json", target_arg(PLAN_TARGET))


@pytest.fixture(scope="module")
def vessel_centre(free_plan) -> np.ndarray:
    best = free_plan["plans"][0]
    return (np.asarray(best["entry_lps_mm"]) + np.asarray(best["target_lps_mm"])) / 2.0


@pytest.fixture(scope="module")
def plan_masks(ct, vessel_centre) -> dict:
    """Decoy (written first) and Vessel (second), a 4 mm sphere on the free best path."""
    return {
        "Decoy": sphere_mask(ct.affine, ct.shape, DECOY, DECOY_R),
        "Vessel": sphere_mask(ct.affine, ct.shape, vessel_centre, VESSEL_R),
    }


@pytest.fixture(scope="module")
def oar_files(ct, plan_masks, tmp_path_factory) -> dict:
    d = tmp_path_factory.mktemp("oar")
    return {fmt: write_format(fmt, d, ct, format_masks(fmt, ct, plan_masks)) for fmt in FORMATS}


# --------------------------------------------------------------------------------------
# The generators, read back by independent readers
# --------------------------------------------------------------------------------------


def test_masks_are_where_they_should_be(ct, static_masks):
    hu, aff = ctbot.load_ct(ct.series)
    assert hu.shape == ct.shape
    np.testing.assert_allclose(aff, ct.affine, atol=1e-6)
    for name, centre, r in (("Decoy", DECOY, DECOY_R), ("Vessel", [-62.0, -64.0, 585.0], VESSEL_R)):
        m = static_masks[name]
        pts = mask_points(m, ct.affine)
        assert m.sum() > 0 and np.linalg.norm(pts - centre, axis=1).max() <= r
    # The decoy lies in the left lung, mirrored from the nodule in the right.
    assert np.median(hu[static_masks["Decoy"]]) < -600
    nodule = sphere_mask(ct.affine, ct.shape, NODULE, NODULE_R)
    np.testing.assert_allclose(mask_points(nodule, ct.affine).mean(0), NODULE, atol=1e-6)


@pytest.mark.parametrize("fmt", FORMATS)
def test_generator_output_reads_back(fmt, ct, static_masks, tmp_path):
    masks = format_masks(fmt, ct, static_masks)
    path = write_format(fmt, tmp_path, ct, masks)
    back = read_format(fmt, path, ct)
    assert list(back) == list(masks) or fmt == "rtstruct"
    assert set(back) == set(masks)
    for name in masks:
        np.testing.assert_array_equal(back[name], masks[name], err_msg=f"{fmt} {name}")
    for_uid = ct.datasets[0].FrameOfReferenceUID
    if fmt.startswith("seg-"):
        ds = pydicom.dcmread(path)
        assert [s.SegmentLabel for s in ds.SegmentSequence] == list(masks)
        assert ds.FrameOfReferenceUID == for_uid
        assert ds.StudyInstanceUID == ct.datasets[0].StudyInstanceUID
        refs = {r.ReferencedSOPInstanceUID for s in ds.ReferencedSeriesSequence
                for r in s.ReferencedInstanceSequence}
        assert refs == {s.SOPInstanceUID for s in ct.datasets}
        if fmt == "seg-binary":
            assert ds.SegmentationType == "BINARY" and ds.BitsAllocated == 1
            assert "MaximumFractionalValue" not in ds
        else:
            assert ds.SegmentationType == "FRACTIONAL" and ds.BitsAllocated == 8
            assert ds.SegmentationFractionalType == "PROBABILITY" and ds.MaximumFractionalValue == 255
            frac = read_seg_with_pydicom(path, ct.affine, ct.shape)["Vessel"]
            # Really fractional: the rim holds values strictly between 0 and 1.
            assert ((frac > 0) & (frac < 1)).any()
            assert frac.min() >= 0.0 and frac.max() <= 1.0
    elif fmt == "rtstruct":
        ds = pydicom.dcmread(path)
        assert ds.Modality == "RTSTRUCT"
        assert [r.ROIName for r in ds.StructureSetROISequence] == list(masks)
        assert ds.ReferencedFrameOfReferenceSequence[0].FrameOfReferenceUID == for_uid
        assert all(r.ReferencedFrameOfReferenceUID == for_uid for r in ds.StructureSetROISequence)
        series = ds.ReferencedFrameOfReferenceSequence[0].RTReferencedStudySequence[0].RTReferencedSeriesSequence[0]
        assert series.SeriesInstanceUID == ct.datasets[0].SeriesInstanceUID
        assert len(series.ContourImageSequence) == len(ct.datasets)
    else:
        _, h = nrrd.read(str(path))
        names = [h[f"Segment{n}_Name"] for n in range(len(masks))]
        assert names == list(masks)
        if fmt == "seg.nrrd-4d":
            by_name = {h[f"Segment{n}_Name"]: n for n in range(len(masks))}
            v, d = by_name["Vessel"], by_name["Decoy"]
            # Vessel: the other layer, the same label value as Decoy.
            assert h[f"Segment{v}_Layer"] != h[f"Segment{d}_Layer"]
            assert h[f"Segment{v}_LabelValue"] == h[f"Segment{d}_LabelValue"] == "1"
            assert (masks["Vessel"] & masks["VesselWall"]).any()


@pytest.mark.parametrize("fmt", ["seg-binary", "rtstruct"])
def test_other_frame_of_reference_is_written(fmt, ct, static_masks, tmp_path):
    other = generate_uid()
    if fmt == "seg-binary":
        path = write_dicom_seg(tmp_path / "seg.dcm", ct.datasets, static_masks, frame_of_reference_uid=other)
        assert pydicom.dcmread(path).FrameOfReferenceUID == other
    else:
        path = write_rtstruct(tmp_path / "rt.dcm", ct.datasets, ct.affine, static_masks, frame_of_reference_uid=other)
        assert pydicom.dcmread(path).ReferencedFrameOfReferenceSequence[0].FrameOfReferenceUID == other


# --------------------------------------------------------------------------------------
# ctbot plan with the segmentations
# --------------------------------------------------------------------------------------


def assert_tube_keeps_out(res: dict, name: str, mask: np.ndarray, affine: np.ndarray,
                          centre=None, radius: float | None = None, exact_voxels: bool = True):
    """Every plan's tube (needle radius + the structure's clearance) stays out of `mask`."""
    oar = next(o for o in res["organs_at_risk"] if o["name"] == name)
    need = float(res["needle_radius_mm"]) + float(oar["clearance_mm"])
    assert res["needle_radius_mm"] > 0 and oar["clearance_mm"] >= 0
    pts = mask_points(mask, affine)
    if exact_voxels:
        assert oar["voxels"] == len(pts)
    else:  # contours rasterised by the reader
        assert abs(oar["voxels"] - len(pts)) <= 0.25 * len(pts)
    for p in res["plans"]:
        a, b = p["entry_lps_mm"], p["target_lps_mm"]
        vox = segment_distance(a, b, pts).min()
        assert vox >= need - VOXEL_TOL, (p["entry_lps_mm"], vox, need)
        # Listed for the structures that come within about 12 mm of the path.
        if name in p["clearances_mm"]:
            assert p["clearances_mm"][name] == pytest.approx(vox, abs=VOXEL_TOL)
        else:
            assert vox > 12.0, (name, vox)
        if centre is not None:
            gap = segment_distance(a, b, centre)[0] - radius
            assert gap >= need - SPHERE_TOL, (p["entry_lps_mm"], gap, need)


@pytest.mark.parametrize("fmt", FORMATS)
def test_vessel_by_name_moves_the_plan(fmt, ct, free_plan, vessel_centre, plan_masks, oar_files, tmp_path):
    res = plan_json(ct, tmp_path / "plan.json", target_arg(PLAN_TARGET), "--organ-at-risk", f"{oar_files[fmt]}:Vessel")
    assert user_organs(res) == ["Vessel"]
    before, after = free_plan["plans"][0], res["plans"][0]
    assert np.linalg.norm(np.subtract(after["entry_lps_mm"], before["entry_lps_mm"])) > 1.0
    # The free best plan runs through the vessel's centre.
    assert segment_distance(before["entry_lps_mm"], before["target_lps_mm"], vessel_centre)[0] < 1e-6
    assert_tube_keeps_out(res, "Vessel", plan_masks["Vessel"], ct.affine, vessel_centre, VESSEL_R,
                          exact_voxels=fmt != "rtstruct")


@pytest.mark.parametrize("fmt", FORMATS)
def test_decoy_by_name_keeps_the_plan(fmt, ct, free_plan, plan_masks, oar_files, tmp_path):
    res = plan_json(ct, tmp_path / "plan.json", target_arg(PLAN_TARGET), "--organ-at-risk", f"{oar_files[fmt]}:Decoy")
    assert user_organs(res) == ["Decoy"]
    np.testing.assert_allclose(res["plans"][0]["entry_lps_mm"], free_plan["plans"][0]["entry_lps_mm"], atol=1.0)
    assert_tube_keeps_out(res, "Decoy", plan_masks["Decoy"], ct.affine, DECOY, DECOY_R,
                          exact_voxels=fmt != "rtstruct")


@pytest.mark.parametrize("fmt", FORMATS)
def test_without_a_name_every_segment_is_an_organ_at_risk(fmt, ct, free_plan, plan_masks, oar_files, tmp_path):
    masks = format_masks(fmt, ct, plan_masks)
    res = plan_json(ct, tmp_path / "plan.json", target_arg(PLAN_TARGET), "--organ-at-risk", str(oar_files[fmt]))
    assert sorted(user_organs(res)) == sorted(masks)
    assert np.linalg.norm(np.subtract(res["plans"][0]["entry_lps_mm"], free_plan["plans"][0]["entry_lps_mm"])) > 1.0
    for name, m in masks.items():
        assert_tube_keeps_out(res, name, m, ct.affine, exact_voxels=fmt != "rtstruct")


@pytest.mark.parametrize("fmt", FORMATS)
def test_an_unknown_name_is_refused_with_the_names_there_are(fmt, ct, oar_files, tmp_path):
    r = run_plan("--ct", str(ct.series), target_arg(PLAN_TARGET), "--organ-at-risk", f"{oar_files[fmt]}:Artery",
                 "--json", str(tmp_path / "plan.json"), "--quiet")
    assert r.returncode != 0
    assert error_line(r.stderr, "Artery", "Decoy", "Vessel"), r.stderr
    assert not (tmp_path / "plan.json").exists()


@pytest.mark.parametrize("fmt", ["seg-binary", "rtstruct"])
def test_another_frame_of_reference_is_refused(fmt, ct, plan_masks, tmp_path):
    other = generate_uid()
    if fmt == "seg-binary":
        path = write_dicom_seg(tmp_path / "seg.dcm", ct.datasets, plan_masks, frame_of_reference_uid=other)
    else:
        path = write_rtstruct(tmp_path / "rt.dcm", ct.datasets, ct.affine, plan_masks, frame_of_reference_uid=other)
    r = run_plan("--ct", str(ct.series), target_arg(PLAN_TARGET), "--organ-at-risk", f"{path}:Vessel",
                 "--json", str(tmp_path / "plan.json"), "--quiet")
    assert r.returncode != 0
    assert error_line(r.stderr.lower(), "frame of reference"), r.stderr


@pytest.mark.parametrize("fmt", FORMATS)
def test_target_from_a_segment(fmt, ct, tmp_path):
    masks = {
        "Decoy": sphere_mask(ct.affine, ct.shape, DECOY, DECOY_R),
        "Nodule": sphere_mask(ct.affine, ct.shape, NODULE, NODULE_R),
    }
    path = write_format(fmt, tmp_path, ct, masks, stem="target")
    res = plan_json(ct, tmp_path / "plan.json", "--target-label", f"{path}:Nodule")
    np.testing.assert_allclose(res["target_lps_mm"], NODULE, atol=1.0)
    for p in res["plans"]:
        np.testing.assert_allclose(p["target_lps_mm"], res["target_lps_mm"], atol=1e-9)


def test_markups_file_holds_the_best_plan(ct, oar_files, tmp_path):
    mrk = tmp_path / "plan.mrk.json"
    res = plan_json(ct, tmp_path / "plan.json", target_arg(PLAN_TARGET),
                    "--organ-at-risk", f"{oar_files['seg-binary']}:Vessel", "--mrk", str(mrk))
    doc = json.loads(mrk.read_text())
    assert doc["@schema"].endswith("/markups-schema-v1.0.3.json#")
    lines = [m for m in doc["markups"] if m["type"] == "Line"]
    assert len(lines) == 1
    line = lines[0]
    assert line["coordinateSystem"] == "LPS"
    pts = line["controlPoints"]
    assert [p["label"] for p in pts] == ["entry", "target"]
    best = res["plans"][0]
    np.testing.assert_allclose(pts[0]["position"], best["entry_lps_mm"], atol=1e-6)
    np.testing.assert_allclose(pts[1]["position"], best["target_lps_mm"], atol=1e-6)
