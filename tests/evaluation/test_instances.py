"""evaluation/instances.py: a preset's draw across sizes."""

from __future__ import annotations


def test_a_preset_across_sizes_is_drawn_at_every_size_alike() -> None:
    """`--instances general-cvrp --num N`: the learner's validation mixture (generate_sets), each
    instance a file-like instance of its own size; a one-size preset keeps its single draw."""
    from common.config import load_config
    from common.vrp import generate
    from common.vrp.generate import generate_sets
    from evaluation.instances import load_instances

    got = load_instances("general-cvrp", None, 18, 0)[0]
    assert [len(f.demand) - 1 for f in got] == [n for n in range(20, 101, 10) for _ in range(2)]
    assert len({f.name for f in got}) == 18
    sets = generate_sets(load_config("general-cvrp").problem, 18, _eval_seed(0))
    assert all((f.coords == s.locs[i].double().numpy()).all()
               for f, (s, i) in zip(got, [(s, i) for s in sets for i in range(s.batch_size)]))
    fixed = load_instances("kool-cvrp20", None, 3, 0)[0]
    ref = generate(load_config("kool-cvrp20").problem, 3, _eval_seed(0))
    assert all((f.coords == ref.locs[i].double().numpy()).all() for i, f in enumerate(fixed))


def _eval_seed(seed: int) -> int:
    from common.vrp import stream_seed
    from common.wire.protocol import Stream

    return stream_seed(seed, Stream.EVAL)
