"""An image registration gives the same transform every time it is run on the same images
(:func:`mri_anatomy.itk.execute_registration`): on several threads ITK sums the metric's
samples in an order that changes from run to run, and the chain's placement, then every stage
after it, differed run to run."""

from __future__ import annotations

import numpy as np
import pytest

from mri_anatomy.itk import execute_registration, sitk_module


def _ellipsoid(shape, centre, radii, level, offset=0.0):
    from scipy import ndimage

    grid = np.indices(shape).astype(np.float32)
    inside = sum(((g - c) / r) ** 2 for g, c, r in zip(grid, centre, radii)) < 1
    return ndimage.gaussian_filter(inside.astype(np.float32) * level + offset, 1.5)


def _register(run):
    sitk = sitk_module()
    fixed = sitk.GetImageFromArray(_ellipsoid((48, 48, 48), (23, 24, 25), (16, 12, 14), 100))
    moving = sitk.GetImageFromArray(_ellipsoid((48, 48, 48), (25, 22, 24), (17, 11, 15), 60,
                                               20.0))
    tx = sitk.AffineTransform(3)
    tx.SetCenter((24.0, 24.0, 24.0))
    reg = sitk.ImageRegistrationMethod()
    reg.SetMetricAsMattesMutualInformation(32)
    reg.SetMetricSamplingStrategy(reg.RANDOM)
    reg.SetMetricSamplingPercentage(0.3, seed=1)
    reg.SetInterpolator(sitk.sitkLinear)
    reg.SetOptimizerAsRegularStepGradientDescent(1.0, 1e-4, 40)
    reg.SetOptimizerScalesFromPhysicalShift()
    reg.SetInitialTransform(tx, inPlace=True)
    run(reg, fixed, moving)
    return np.asarray(tx.GetParameters())


def test_a_registration_run_again_gives_the_same_transform_to_the_bit():
    sitk = sitk_module()
    before = sitk.ProcessObject.GetGlobalDefaultNumberOfThreads()
    first = _register(execute_registration)
    assert sitk.ProcessObject.GetGlobalDefaultNumberOfThreads() == before  # restored
    for _ in range(3):
        assert np.array_equal(_register(execute_registration), first)
    # it registered: the moving ellipsoid's centre was brought onto the fixed one's
    assert np.abs(first[9:]).max() > 0.5


def test_the_thread_count_is_restored_when_the_registration_fails():
    sitk = sitk_module()
    before = sitk.ProcessObject.GetGlobalDefaultNumberOfThreads()
    reg = sitk.ImageRegistrationMethod()
    # a 3-D image against a 2-D one: SimpleITK refuses before ITK runs (a bare registration
    # method on two equal images, refused once, registers with an identity in SimpleITK 2.6)
    fixed = sitk.GetImageFromArray(np.zeros((4, 4, 4), np.float32))
    moving = sitk.GetImageFromArray(np.zeros((4, 4), np.float32))
    with pytest.raises(RuntimeError, match="dimensionality"):
        execute_registration(reg, fixed, moving)
    assert sitk.ProcessObject.GetGlobalDefaultNumberOfThreads() == before
