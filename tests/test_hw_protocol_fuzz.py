"""Property-based fuzzing of the TMAP parser (hypothesis).

Random bytes, truncations, bit flips, garbage, duplicated and reordered
packets, arbitrary chunking: no exception escapes, every injected loss is
counted exactly once, and every packet that comes out is bit-exact.
"""

from __future__ import annotations

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vinejax.hw import protocol as P

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _feed_chunked(parser: P.PacketParser, data: bytes, cuts: list[int]) -> list[P.Packet]:
    out: list[P.Packet] = []
    pos = 0
    for c in sorted(set(min(c, len(data)) for c in cuts)):
        out += parser.feed(data[pos:c])
        pos = c
    out += parser.feed(data[pos:])
    return out


@SETTINGS
@given(data=st.binary(max_size=4000), cuts=st.lists(st.integers(0, 4000), max_size=8))
def test_random_bytes_never_raise(data, cuts):
    parser = P.PacketParser()
    got = _feed_chunked(parser, data, cuts)
    s = parser.stats
    assert s.bytes_in == len(data)
    assert s.bytes_in == s.bytes_packets + s.bytes_skipped + parser.buffered
    got += parser.close()
    assert s.bytes_in == s.bytes_packets + s.bytes_skipped and parser.buffered == 0
    assert len(got) == s.packets  # random bytes virtually never form a valid packet


OPS = st.sampled_from(["keep"] * 6 + ["drop", "trunc", "flip", "dup", "swap", "garbage"])


@st.composite
def faulty_streams(draw):
    fmt = draw(st.sampled_from(list(P.SampleFormat)))
    nch = draw(st.integers(1, 8))
    ns = draw(st.sampled_from([1, 16, 128]))
    n = draw(st.integers(2, 24))
    seed = draw(st.integers(0, 2**32 - 1))
    start_seq = draw(st.sampled_from([0, 2**32 - 5]))
    ops = draw(st.lists(OPS, min_size=n, max_size=n))
    extra = [draw(st.integers(0, 10_000)) for _ in range(n)]
    garbage = draw(st.lists(st.binary(min_size=1, max_size=64), min_size=n, max_size=n))
    cuts = draw(st.lists(st.integers(0, 60_000), max_size=10))
    return fmt, nch, ns, n, seed, start_seq, ops, extra, garbage, cuts


@SETTINGS
@given(spec=faulty_streams())
def test_faults_are_counted_and_intact_packets_bit_exact(spec):
    fmt, nch, ns, n, seed, start_seq, ops, extra, garbage, cuts = spec
    rng = np.random.default_rng(seed)
    originals: dict[int, tuple[bytes, P.Packet | None]] = {}
    pkts: list[bytes] = []
    sidx = 0
    for k in range(n):
        seq = (start_seq + k) % 2**32
        if k % 7 == 6:  # an INFO packet now and then (it has a seq too)
            b = P.encode_info({"k": k}, seq=seq)
        else:
            raw = P.float_to_raw(rng.uniform(-1.2, 1.2, (ns, nch)), fmt)
            b = P.encode_packet(
                P.encode_raw(raw, fmt),
                seq=seq,
                sample_index=sidx,
                n_samples=ns,
                n_channels=nch,
                sample_format=fmt,
                t_us=k * 2902,
            )
            sidx += ns
        pkts.append(b)
        originals[seq] = b

    # apply the faults
    order = list(range(n))
    k = 0
    while k < n - 1:
        if ops[k] == "swap":
            order[k], order[k + 1] = order[k + 1], order[k]
            k += 2
        else:
            k += 1
    stream = bytearray()
    for pos, k in enumerate(order):
        b = bytearray(pkts[k])
        op = ops[pos]
        if op == "drop":
            continue
        if op == "trunc":
            b = b[: extra[pos] % len(b)]
        elif op == "flip":
            bit = extra[pos] % (8 * len(b))
            b[bit // 8] ^= 1 << (bit % 8)
        elif op == "garbage":
            stream += garbage[pos]
        stream += b
        if op == "dup":
            stream += b

    parser = P.PacketParser()
    got = _feed_chunked(parser, bytes(stream), cuts) + parser.close()
    s = parser.stats

    # every packet that comes out is an original, bit for bit
    for p in got:
        ref = P.PacketParser().feed(originals[p.seq])[0]
        assert p == ref
        if p.is_audio:
            np.testing.assert_array_equal(p.raw(), ref.raw())
    # in order, never twice
    rel = [(p.seq - start_seq) % 2**32 for p in got]
    assert rel == sorted(set(rel))
    # every loss between the first and last packet out is counted exactly once
    if rel:
        missing = [r for r in range(rel[0], rel[-1] + 1) if r not in set(rel)]
        assert s.packets_lost == len(missing)
        audio = [r for r in rel if r % 7 != 6]
        audio_missing = [r for r in missing if r % 7 != 6 and audio and audio[0] < r < audio[-1]]
        assert s.samples_lost == ns * len(audio_missing)
        assert s.device_samples_lost == 0
    assert s.bytes_in == len(stream) == s.bytes_packets + s.bytes_skipped
    assert s.packets == len(got)
