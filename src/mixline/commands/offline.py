"""`mixline offline`: CQL (or behaviour cloning) from a Minari dataset, with progress, TensorBoard,
atomic checkpoints and --resume; exports the deterministic policy."""
from __future__ import annotations

import argparse
import json

from mixline.workflows.offline import ALGOS


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "offline", help="learn a policy offline from a dataset (CQL on SAC, or BC)",
        description="Trains CQL(H) on SAC (twin Q, automatic entropy, importance-sampled logsumexp over random "
                    "and policy actions, Lagrange alpha' with a target gap, optional BC warm start) or a "
                    "behaviour-cloning baseline (--algo bc) on a dataset written by `mixline collect`. "
                    "Observations are normalized by the dataset's statistics inside the policy.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--dataset", default=None, help="dataset folder (from mixline collect)")
    p.add_argument("--algo", choices=ALGOS, default="cql",
                   help="cql: CQL(H) on SAC; cql_bc: CQL with a BC term (CQL+BC); cql_awr: CQL's critics with an "
                        "advantage-weighted actor (CQL-AWR); iql: implicit Q-learning; "
                        "bc: behaviour cloning; filtered_bc: BC on the successful episodes only")
    p.add_argument("--preset", default="cpu", help="mixline/configs/offline/<preset>.yaml or a YAML path")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config key (sections run, cql)")
    p.add_argument("--run-dir", default=None, help="default: runs/offline/<algo>-<preset>-s<seed>")
    p.add_argument("--resume", action="store_true", help="continue the run in --run-dir")
    p.add_argument("--json", action="store_true")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=run)


def run(args) -> int:
    from mixline.workflows.offline import OfflineSpec, learn_offline
    result = learn_offline(OfflineSpec(dataset=args.dataset, algo=args.algo, preset=args.preset, sets=tuple(args.sets),
                                       run_dir=args.run_dir, resume=args.resume, quiet=args.quiet))
    if isinstance(result, str):  # ranks other than 0: only the stop reason
        return 130 if result == "interrupted" else 0
    print(json.dumps(result.to_dict(), indent=None if not args.json else 2))
    return 130 if result.stop == "interrupted" else 0
