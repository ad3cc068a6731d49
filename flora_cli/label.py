"""``flora label serve``: the labelling page for a human-oracle trial (``oracle.kind: human``)."""

from __future__ import annotations

import argparse
from typing import Any


def cmd_serve(args: argparse.Namespace) -> int:
    from flora.preferences.label_queue import LabelQueue, redact
    from labelling.clips import ClipCache
    from labelling.serve import LabelServer, is_loopback

    queue = LabelQueue(args.queue)
    server = LabelServer(queue, args.host, args.port, args.study, clips=ClipCache(args.clips))
    print(f"label queue {redact(queue.url)}; study {args.study or '(the newest in the queue)'}")
    if not is_loopback(server.host):
        print(f"warning: listening on {server.host}, not loopback: anyone who can reach it and has the token "
              f"can answer (use a trusted network, or an SSH tunnel to the loopback default instead)")
    print(f"open {server.url}", flush=True)
    server.serve_forever()
    return 0


def cmd_agreement(args: argparse.Namespace) -> int:
    """The annotators' measurements of one study, from the queue alone (:mod:`flora.preferences.agreement`): gold
    and inter-annotator agreement and latency, as the trial logs them, counting answers given after it ended (a
    second annotator who labels the gold pairs later). Target agreement on ordinary pairs needs their rewards,
    which only the trial has; it is in the trial's metrics."""
    import json

    from flora.errors import DataError
    from flora.preferences.agreement import summarise
    from flora.preferences.label_queue import LabelQueue, redact

    queue = LabelQueue(args.queue)
    names = queue.studies()
    study = args.study or (names[0] if names else "")
    if study not in names:
        raise DataError(f"--study {study!r}: no such study in label queue {redact(queue.url)}")
    metrics = summarise(queue.annotations(study))
    if args.json:
        print(json.dumps({"study": study, **metrics}, indent=1, sort_keys=True))
    else:
        print(f"study {study} in {redact(queue.url)}")
        for key in sorted(metrics):
            print(f"  {key:<48} {metrics[key]:.4g}")
    return 0


def add_parsers(sub: Any) -> None:
    from flora.preferences.label_queue import DEFAULT_QUEUE
    from labelling.serve import DEFAULT_HOST, DEFAULT_PORT

    label = sub.add_parser("label", help="label a human-oracle trial's pairs yourself (needs the label extra)")
    lsub = label.add_subparsers(dest="label_command", required=True)
    s = lsub.add_parser("serve", help="serve the labelling page for the queued pairs",
                        description="Serve the next queued pair of a trial with oracle.kind human as two clips side "
                                    "by side; answer with the buttons or the keys <- / -> (left / right better), "
                                    "down or = (equal), s (skip). Every request needs the token printed at start "
                                    "(the printed URL carries it).")
    s.add_argument("--queue", default="", help=f"the label queue: oracle.queue of the trial (default {DEFAULT_QUEUE})")
    s.add_argument("--study", default="", help="the study to label (default: the newest in the queue)")
    s.add_argument("--host", default=DEFAULT_HOST, help=f"address to bind (default {DEFAULT_HOST}: this machine only)")
    s.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"port (default {DEFAULT_PORT}; 0 = any free one)")
    s.add_argument("--clips", default="", help="where rendered clips are cached (default $FLORA_CACHE/clips)")
    s.set_defaults(func=cmd_serve)
    a = lsub.add_parser("agreement", help="the annotators' gold and inter-annotator agreement and latency of a study")
    a.add_argument("--queue", default="", help=f"the label queue (default {DEFAULT_QUEUE})")
    a.add_argument("--study", default="", help="the study (default: the newest in the queue)")
    a.add_argument("--json", action="store_true", help="print the metrics as JSON")
    a.set_defaults(func=cmd_agreement)
