"""logs._mcapio.McapWriter read back by the official mcap reader: many chunks, their
summary (chunk indexes kept serialized while writing) and every message by index."""

from __future__ import annotations

import tracemalloc

T0_NS = 1_700_000_000_000_000_000


def test_many_chunks_are_indexed_in_the_summary_and_read_back_by_index(tmp_path) -> None:
    from mcap.reader import make_reader

    from logs._mcapio import McapWriter

    with open(tmp_path / "t.mcap", "w+b") as f:  # a file: the bytes written are not held
        w = McapWriter(f, chunk_size_bytes=512)
        w.start()
        schema = w.add_schema("s", "jsonschema", b"{}")
        channels = [w.add_channel(f"swarm/t/uav{k}/uwb", "json", schema) for k in range(1, 29)]
        sent = [(channels[n % len(channels)], T0_NS + n * 1_000_000, b'{"n": %d}' % n)
                for n in range(6000)]
        for ch, t_ns, data in sent[:3000]:
            w.add_message(ch, t_ns, t_ns, 0, data)
        chunks_before = w._chunk_count
        tracemalloc.start()
        before, _ = tracemalloc.get_traced_memory()
        for ch, t_ns, data in sent[3000:]:  # ~300 more chunks: what their indexes cost
            w.add_message(ch, t_ns, t_ns, 0, data)
        held, _ = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        per_chunk_b = (held - before) / (w._chunk_count - chunks_before)
        w.finish()
        f.seek(0)
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        chunks = summary.chunk_indexes
        assert len(chunks) == summary.statistics.chunk_count > 300
        assert [c.chunk_start_offset for c in chunks] == sorted(
            c.chunk_start_offset for c in chunks)
        assert all(c.message_start_time <= c.message_end_time for c in chunks)
        got = [(ch.id, m.log_time, m.data) for _s, ch, m in reader.iter_messages()]
    assert got == sent  # every message, in order, found through the chunk indexes
    print(f"writer memory held per closed chunk: {per_chunk_b:.0f} B")
    # as ChunkIndex objects 1.3 KB each here (11 channels a chunk), 2.4 KB with 28
    assert per_chunk_b < 1000, per_chunk_b
