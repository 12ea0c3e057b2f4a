"""Regenerate the committed speech clips of vinejax/rescue/speech/ (issue 15's test data).

Nobody tuned these clips: they are what espeak-ng says for fixed phrases, resampled and
normalised by the fixed recipe below. Run from anywhere::

    python tests/data/rescue/make_speech.py            # rewrite vinejax/rescue/speech/*.wav
    python tests/data/rescue/make_speech.py --check    # compare with the committed ones

Recipe per clip (see README.md): ``espeak-ng -v VOICE -s SPEED -w raw.wav TEXT`` (22.05 kHz,
16-bit mono), samples to float, ``scipy.signal.resample_poly(x, 2, 1)`` to 44.1 kHz,
trimmed to the first/last sample whose magnitude exceeds -40 dB of the clip's peak with
PAD_S of context each side, scaled to a peak of PEAK (-1 dBFS), rounded to 16-bit PCM.
Needs espeak-ng (Debian package ``espeak-ng``) and scipy.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
#: Where the clips live: inside the package, so a plain install ships them.
OUT = HERE.parents[2] / "vinejax" / "rescue" / "speech"
#: Output sample rate (Hz): the paper's 44.1 kHz.
FS = 44100
#: espeak-ng's native rate (Hz).
ESPEAK_FS = 22050
#: Speaking rate (words per minute), espeak-ng's -s.
SPEED = 175
#: Trim threshold relative to the clip's peak (dB) and context kept each side (s).
TRIM_DB = -40.0
PAD_S = 0.03
#: Output peak (full scale 1): -1 dBFS.
PEAK = 10 ** (-1 / 20)
#: (file stem, espeak-ng voice, text): rescue-like calls, two English accents, a female
#: variant and German, so the tests do not depend on one voice's spectrum.
PHRASES = (
    ("help_en-us", "en-us", "Help!"),
    ("help_i_am_here_en", "en", "Help, I am here."),
    ("over_here_trapped_en-f3", "en+f3", "Over here, I am trapped."),
    ("counting_en-us", "en-us", "One, two, three."),
    ("hilfe_hier_de", "de", "Hilfe, hier!"),
    ("can_you_hear_me_en-f3", "en+f3", "Can you hear me?"),
)


def espeak_version() -> str:
    """The first line of ``espeak-ng --version``."""
    out = subprocess.run(["espeak-ng", "--version"], capture_output=True, text=True, check=True)
    return out.stdout.strip().splitlines()[0]


def render(voice: str, text: str) -> np.ndarray:
    """One clip as int16 samples at :data:`FS` (the recipe of the module docstring)."""
    from scipy.io import wavfile
    from scipy.signal import resample_poly

    with tempfile.TemporaryDirectory() as tmp:
        raw = Path(tmp) / "raw.wav"
        subprocess.run(
            ["espeak-ng", "-v", voice, "-s", str(SPEED), "-w", str(raw), text], check=True
        )
        fs, x = wavfile.read(raw)
    if fs != ESPEAK_FS or x.ndim != 1:
        raise RuntimeError(f"espeak-ng wrote {fs} Hz, shape {x.shape}; expected {ESPEAK_FS} mono")
    y = resample_poly(x.astype(np.float64) / 32768.0, FS // ESPEAK_FS, 1)
    loud = np.nonzero(np.abs(y) > np.max(np.abs(y)) * 10 ** (TRIM_DB / 20))[0]
    pad = int(round(PAD_S * FS))
    y = y[max(loud[0] - pad, 0) : loud[-1] + pad + 1]
    y = y * (PEAK / np.max(np.abs(y)))
    return np.round(y * 32767.0).astype(np.int16)


def main(argv: list[str] | None = None) -> int:
    from scipy.io import wavfile

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="compare with the committed WAVs")
    ap.add_argument(
        "--out", type=Path, default=OUT, help="output folder (default: vinejax/rescue/speech)"
    )
    args = ap.parse_args(argv)
    if shutil.which("espeak-ng") is None:
        print("make_speech: espeak-ng is not installed (apt-get install espeak-ng)")
        return 2
    print(espeak_version())
    total, bad = 0, 0
    for stem, voice, text in PHRASES:
        y = render(voice, text)
        path = args.out / f"{stem}.wav"
        if args.check:
            fs, old = wavfile.read(path)
            same = fs == FS and old.shape == y.shape and np.array_equal(old, y)
            bad += not same
            print(f"{path.name}: {'same' if same else 'DIFFERENT'}")
        else:
            wavfile.write(path, FS, y)
            total += path.stat().st_size
            print(f"{path.name}: {voice!r} {text!r} {y.size / FS:.2f} s")
    if not args.check:
        print(f"total {total / 1024:.0f} KiB")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
