"""The argparse types every command shares (``sawam.experiment``): whole numbers, fractions, decays, image sizes."""
import argparse

import pytest

from sawam.experiment import count, decay, fraction, image_size, positive_int


def test_whole_numbers_and_fractions():
    assert positive_int("3") == 3 and count("0") == 0
    for fn, bad, low in ((positive_int, "0", 1), (positive_int, "x", 1), (count, "-1", 0)):
        with pytest.raises(argparse.ArgumentTypeError, match=f"expected a whole number >= {low}, got '{bad}'"):
            fn(bad)
    assert fraction("0.25") == 0.25
    for bad in ("0", "1", "nan", "half", "-0.5"):
        with pytest.raises(argparse.ArgumentTypeError, match=f"strictly between 0 and 1, got '{bad}'"):
            fraction(bad)
    assert decay("0") == 0.0 and decay("0.999") == 0.999
    for bad in ("1", "-0.1", "nan", "off"):
        with pytest.raises(argparse.ArgumentTypeError, match=f"expected a decay in \\[0, 1\\) \\(0: off\\), got '{bad}'"):
            decay(bad)


def test_image_size_is_n_or_height_by_width():
    assert image_size("128") == (128, 128) and image_size("96x128") == (96, 128) == image_size("96X128")
    assert image_size("96,128") == (96, 128)  # what sim's --image-size took
    for bad in ("", "0", "64x0", "axb", "1x2x3", "x64"):
        with pytest.raises(argparse.ArgumentTypeError, match=f"expected N or HxW positive pixels .*, got '{bad}'"):
            image_size(bad)
