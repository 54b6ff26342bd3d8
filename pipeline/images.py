"""Images stage: a folder of photographs from one camera -> decoded, downscaled images.

:func:`load_images` reads every ``.jpg/.jpeg/.png/.tif/.tiff`` file (any letter case) of a folder,
in natural name order (``img2`` before ``img10``), decodes each once from its bytes
(``cv2.imdecode``, so non-ASCII paths work; EXIF orientation is *ignored* so every image stays
in the sensor's frame, which is what "one camera, one K" means), and downscales it with
``INTER_AREA`` so its long side is at most ``max_size`` pixels.

Coordinates follow the project's convention (origin at the centre of the top-left pixel). A
resize by factors ``(sx, sy)`` maps ``x_work = (x_orig + 0.5) * sx - 0.5``; :class:`ImageSet`
keeps ``(sx, sy)`` so that points and K found on the working images are reported for the images
as given (:meth:`ImageSet.to_original`, :meth:`ImageSet.K_to_original`).
"""

from __future__ import annotations

import hashlib
import os
import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from pipeline.log import get_logger, progress
from sfmcal.errors import NotEnoughDataError
from pipeline.errors import InputError

log = get_logger("images")

IMAGE_EXTENSIONS = frozenset({".jpg", ".jpeg", ".png", ".tif", ".tiff"})
#: Picture formats that are not read (named in the message when too few images remain).
OTHER_PICTURE_EXTENSIONS = frozenset({".webp", ".bmp", ".gif", ".heic", ".heif", ".jp2", ".avif", ".pgm",
                                      ".ppm", ".pnm", ".exr", ".dng", ".cr2", ".nef", ".arw", ".raw"})
#: An image whose shorter side is below this many pixels is "too small" (skipped).
MIN_SIDE = 16
#: Self-calibration needs at least three views (the seed's modulus constraint, §4.4).
MIN_IMAGES = 3
#: Default long-side limit in pixels (``--max-size``).
DEFAULT_MAX_SIZE = 1600


@dataclass
class ImageSet:
    """The decoded images of one camera, all of one size.

    Attributes
    ----------
    names: file names (no folder), in processing order; index i everywhere below.
    colour: list of (h, w, 3) uint8 **RGB** working images.
    grey: list of (h, w) uint8 working images.
    original_size: (width, height) of the images as given.
    size: (width, height) of the working images.
    scale: (sx, sy) = size / original_size per axis (1.0 when not downscaled).
    file_hashes: SHA-256 of each file's bytes (for the cache fingerprint).
    skipped: ``(name, reason)`` of files that were not used (unreadable, duplicate).
    folder: the folder they came from.
    """

    names: list[str]
    colour: list[np.ndarray]
    grey: list[np.ndarray]
    original_size: tuple[int, int]
    size: tuple[int, int]
    scale: tuple[float, float]
    file_hashes: list[str]
    skipped: list[tuple[str, str]] = field(default_factory=list)
    folder: Path | None = None

    def __len__(self) -> int:
        return len(self.names)

    def fingerprint_parts(self) -> dict:
        """What identifies these inputs for the stage cache (names, file hashes, sizes)."""
        return {
            "names": list(self.names),
            "file_hashes": list(self.file_hashes),
            "original_size": list(self.original_size),
            "size": list(self.size),
        }

    def _affine(self) -> np.ndarray:
        """(3, 3) A with x_work = A x_orig (homogeneous, pixel-centre convention)."""
        sx, sy = self.scale
        return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])

    def to_original(self, xy: np.ndarray) -> np.ndarray:
        """Working-image pixels (..., 2) -> original-image pixels (..., 2).

        ``x_orig = (x_work + 0.5) / sx - 0.5`` (and the same in y).
        """
        xy = np.asarray(xy, dtype=float)
        s = np.asarray(self.scale, dtype=float)
        return (xy + 0.5) / s - 0.5

    def to_working(self, xy: np.ndarray) -> np.ndarray:
        """Original-image pixels (..., 2) -> working-image pixels (..., 2)."""
        xy = np.asarray(xy, dtype=float)
        s = np.asarray(self.scale, dtype=float)
        return (xy + 0.5) * s - 0.5

    def K_to_original(self, K: np.ndarray) -> np.ndarray:
        """K (3, 3) of the working images -> K (3, 3) of the original images (K[2,2] = 1)."""
        K_o = np.linalg.solve(self._affine(), np.asarray(K, dtype=float))
        return K_o / K_o[2, 2]

    def K_to_working(self, K: np.ndarray) -> np.ndarray:
        """K (3, 3) of the original images -> K (3, 3) of the working images."""
        K_w = self._affine() @ np.asarray(K, dtype=float)
        return K_w / K_w[2, 2]


def _natural_key(name: str) -> list:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def _list_names(names: list[str], limit: int = 5) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f" and {len(names) - limit} more" if len(names) > limit else "")


def working_size(original_size: tuple[int, int], max_size: int) -> tuple[int, int]:
    """(w, h) after scaling so the long side is at most ``max_size`` (never enlarged)."""
    w, h = original_size
    s = min(1.0, max_size / max(w, h))
    return max(1, int(round(w * s))), max(1, int(round(h * s)))


def find_image_files(folder: str | os.PathLike) -> tuple[list[Path], list[str]]:
    """Image files of ``folder`` in natural order, and the names of other files there.

    Raises SfmcalError (EXIT_INPUT) if the folder is missing or not a folder.
    """
    folder = Path(folder)
    if not folder.exists():
        raise InputError(
            f"image folder '{folder}' does not exist; pass the folder that holds your photographs",
        )
    if not folder.is_dir():
        raise InputError(
            f"'{folder}' is a file, not a folder; pass the folder that holds your photographs",
        )
    files, others = [], []
    try:
        for p in folder.iterdir():
            if not p.is_file():
                continue
            (files if p.suffix.lower() in IMAGE_EXTENSIONS else others).append(p)
    except PermissionError as e:
        raise InputError(
            f"cannot read the image folder '{folder}' (permission denied: it needs the r and x "
            "permissions); fix them, e.g. chmod u+rx, or copy the photographs elsewhere",
        ) from e
    except OSError as e:
        raise InputError(f"cannot read the image folder '{folder}' ({e.strerror or e}); pass a readable "
                         "folder") from e
    files.sort(key=lambda p: _natural_key(p.name))
    return files, sorted(p.name for p in others)


def _printable(name: str) -> str:
    """A file name as the user's shell shows it, even when it is not valid UTF-8."""
    return os.fsencode(name).decode("utf-8", "backslashreplace")


def check_names(names: list[str], folder: Path, colmap_text: bool = False) -> None:
    """Refuse, before any work (exit 3), image file names the outputs cannot carry.

    - not valid UTF-8: calibration.json, the COLMAP model and the report are UTF-8 text;
    - with white space, when the COLMAP model is to be written as text (``colmap_text``,
      ``--colmap-text``): COLMAP's text model ends a name at the first space (COLMAP and pycolmap
      read ``my photo.png`` back as ``my``). The binary model, the PLY and JSON outputs carry
      any name, so by default such names are used as they are.
    """
    bad_utf8 = []
    for n in names:
        try:
            n.encode("utf-8")
        except UnicodeEncodeError:
            bad_utf8.append(_printable(n))
    if bad_utf8:
        raise InputError(
            f"{len(bad_utf8)} image file name{'s' if len(bad_utf8) > 1 else ''} in '{_printable(str(folder))}' "
            f"{'are' if len(bad_utf8) > 1 else 'is'} not valid UTF-8 "
            f"({_list_names(bad_utf8, 3)}); the outputs are UTF-8 text: rename them "
            "(e.g. convmv -f latin1 -t utf8)")
    spaced = [repr(n) for n in names if any(ch.isspace() for ch in n)] if colmap_text else []
    if spaced:
        raise InputError(
            f"{len(spaced)} image file name{'s' if len(spaced) > 1 else ''} in '{folder}' "
            f"contain{'' if len(spaced) > 1 else 's'} white space ({_list_names(spaced, 3)}), which "
            "COLMAP's text model (--colmap-text) cannot hold; rename them (e.g. spaces to _) or leave out "
            "--colmap-text (the binary model carries any name)")


#: one decoded file: (name, SHA-256 of its bytes, SHA-1 of its pixels, original (w, h), working BGR image (h, w, 3))
Decoded = tuple[str, str, str, tuple[int, int], np.ndarray]


def load_images(folder: str | os.PathLike, max_size: int = DEFAULT_MAX_SIZE, colmap_text: bool = False) -> ImageSet:
    """Load one camera's photographs from ``folder``.

    Parameters
    ----------
    folder: a folder of ``.jpg/.jpeg/.png/.tif/.tiff`` files (any letter case).
    max_size: the working images' long side is at most this many pixels (default 1600).
    colmap_text: the COLMAP model will be written as text: names with white space are refused
    (:func:`check_names`).

    Returns
    -------
    ImageSet, with ``len >= 3``.

    Raises
    ------
    SfmcalError
        EXIT_INPUT: folder missing / not a folder / holds no images; images of different sizes
        (the odd ones are named). EXIT_TOO_LITTLE_DATA: fewer than 3 usable images once
        unreadable files and exact duplicates are set aside.

    Unreadable files and exact duplicates (same decoded pixels) are skipped with a warning that
    names them. The steps: :func:`image_files`, :func:`decode_images`, :func:`check_enough`,
    :func:`check_one_size`, :func:`drop_duplicates`, :func:`image_set`.
    """
    if max_size < 16:
        raise InputError(f"--max-size {max_size} is too small; use at least 16 (default 1600)")
    folder = Path(folder)
    files, others = image_files(folder, colmap_text)
    pictures = [n for n in others if Path(n).suffix.lower() in OTHER_PICTURE_EXTENSIONS]
    ignored = (f"; {_list_names(pictures, 3)} {'is' if len(pictures) == 1 else 'are'} ignored: only .jpg, .jpeg, "
               ".png, .tif and .tiff are read (convert them)") if pictures else ""
    decoded, unreadable = decode_images(files, max_size)
    skipped = list(unreadable)
    check_enough(decoded, unreadable, folder, ignored)
    check_one_size(decoded, folder)
    kept = drop_duplicates(decoded, skipped, folder, ignored)
    for name, reason in skipped:
        log.warning(f"skipping {name}: it {reason}")
    return image_set(kept, skipped, folder, max_size)


def image_files(folder: Path, colmap_text: bool) -> tuple[list[Path], list[str]]:
    """:func:`find_image_files` of ``folder``, refusing (exit 3) a folder without images and names
    the outputs cannot carry (:func:`check_names`). Returns (image files, names of the other files)."""
    files, others = find_image_files(folder)
    if not files:
        pictures = [n for n in others if Path(n).suffix.lower() in OTHER_PICTURE_EXTENSIONS]
        extra = f" (it holds {len(others)} other files: {_list_names(pictures + [n for n in others if n not in pictures], 3)}" \
                + (f"; {len(pictures)} of them pictures in formats that are not read: convert them" if pictures else "") \
                + ")" if others else ""
        raise InputError(
            f"no images (.jpg, .jpeg, .png, .tif, .tiff) in '{folder}'{extra}; "
            "pass the folder that holds your photographs",
        )
    if others:
        log.debug(f"ignoring {len(others)} files that are not images: {_list_names(others)}")
    check_names([p.name for p in files], folder, colmap_text)
    return files, others


def decode_images(files: list[Path], max_size: int) -> tuple[list[Decoded], list[tuple[str, str]]]:
    """Each file decoded once from its bytes (EXIF orientation ignored) and downscaled at once to a
    long side of at most ``max_size`` (``INTER_AREA``; only working images are kept in memory).
    Returns (the decoded files, in order; ``(name, reason)`` of those that could not be used:
    unreadable, not an image, under ``MIN_SIDE`` px)."""
    decoded = []  # (name, file_hash, pixel_hash, original (w, h), working BGR image)
    unreadable = []
    for path in progress(files, "reading images"):
        try:
            data = path.read_bytes()
        except OSError as e:
            unreadable.append((path.name, f"cannot be read ({e.strerror})"))
            continue
        buf = np.frombuffer(data, dtype=np.uint8)
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION) if buf.size else None
        if img is None or img.ndim != 3:
            unreadable.append((path.name, "is not a readable image"))
            continue
        if min(img.shape[:2]) < MIN_SIDE:
            unreadable.append((path.name, f"is too small ({img.shape[1]}x{img.shape[0]} px; at least "
                                          f"{MIN_SIDE} px on each side are needed)"))
            continue
        h, w = img.shape[:2]
        pixel_hash = hashlib.sha1(np.ascontiguousarray(img).tobytes()).hexdigest()
        work = working_size((w, h), max_size)
        if work != (w, h):  # downscale at once: only working images are kept in memory
            img = cv2.resize(img, work, interpolation=cv2.INTER_AREA)
        decoded.append((path.name, hashlib.sha256(data).hexdigest(), pixel_hash, (w, h), img))
    return decoded, unreadable


def check_enough(decoded: list[Decoded], unreadable: list[tuple[str, str]], folder: Path, ignored: str) -> None:
    """Refuse (exit 5) fewer than ``MIN_IMAGES`` decoded images, saying which files could not be used
    and why; ``ignored``: the clause naming the pictures in formats that are not read."""
    if len(decoded) < MIN_IMAGES:
        small = [n for n, r in unreadable if r.startswith("is too small")]
        bad = [n for n, r in unreadable if not r.startswith("is too small")]
        why = "; ".join(([f"{_list_names(bad)} could not be read as images"] if bad else [])
                        + ([f"{_list_names(small)} {'is' if len(small) == 1 else 'are'} too small "
                            f"(under {MIN_SIDE} px)"] if small else []))
        raise NotEnoughDataError(
            f"only {len(decoded)} usable images in '{folder}'{f' ({why})' if why else ''}; self-calibration needs "
            f"at least {MIN_IMAGES} photographs of one scene from one camera{ignored}",
        )


def check_one_size(decoded: list[Decoded], folder: Path) -> None:
    """Refuse (exit 3) images of more than one size (one camera), naming those that differ from
    the most common size (ties: the first image's) and hinting at a 90-degree turn."""
    sizes = [d[3] for d in decoded]
    size_values, counts = np.unique(np.array(sizes), axis=0, return_counts=True)
    if len(size_values) > 1:
        # the reference size: the most common one, ties broken by the first image's size
        best = counts.max()
        candidates = {tuple(int(v) for v in s) for s, c in zip(size_values, counts) if c == best}
        ref = next(s for s in sizes if s in candidates)
        odd = [f"{n} ({s[0]}x{s[1]})" for n, _, _, s, _ in decoded if s != ref]
        rotated = any(s == (ref[1], ref[0]) for s in sizes)
        hint = " (turned by 90 degrees? use the files as the camera wrote them)" if rotated else ""
        raise InputError(
            f"images must all have one size (one camera): {len(odd)} of {len(decoded)} differ from "
            f"{ref[0]}x{ref[1]}: {_list_names(odd)}{hint}; move them out of '{folder}'",
        )


def drop_duplicates(decoded: list[Decoded], skipped: list[tuple[str, str]], folder: Path, ignored: str) -> list[Decoded]:
    """The decoded images without exact duplicates (same pixels; the first is kept, the others
    appended to ``skipped``); refuses (exit 5) fewer than ``MIN_IMAGES`` distinct images."""
    seen: dict[str, str] = {}
    kept = []
    for d in decoded:
        if d[2] in seen:
            skipped.append((d[0], f"is an exact duplicate of {seen[d[2]]}"))
            continue
        seen[d[2]] = d[0]
        kept.append(d)
    if len(kept) < MIN_IMAGES:
        dups = [f"{n} = {seen[h]}" for n, _, h, _, _ in decoded if seen[h] != n]
        raise NotEnoughDataError(
            f"only {len(kept)} distinct images in '{folder}' (exact duplicates: {_list_names(dups)}); "
            f"self-calibration needs at least {MIN_IMAGES} different photographs of one scene{ignored}",
        )
    return kept


def image_set(kept: list[Decoded], skipped: list[tuple[str, str]], folder: Path, max_size: int) -> ImageSet:
    """The ImageSet of the kept images (one size): RGB and grey working images, sizes and scale."""
    original = kept[0][3]
    size = working_size(original, max_size)
    scale = (size[0] / original[0], size[1] / original[1])
    colour, grey = [], []
    for _, _, _, _, img in kept:
        colour.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        grey.append(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
    log.info(
        f"images: {len(kept)} of {original[0]}x{original[1]} px"
        + (f", working at {size[0]}x{size[1]}" if size != original else "")
    )
    return ImageSet(
        names=[d[0] for d in kept],
        colour=colour,
        grey=grey,
        original_size=(int(original[0]), int(original[1])),
        size=(int(size[0]), int(size[1])),
        scale=scale,
        file_hashes=[d[1] for d in kept],
        skipped=skipped,
        folder=folder,
    )
