"""Closed-loop evaluation: metrics of an episode, the evaluation of drivers over scenarios and
seeds, its reports, videos, the Lightning callback and the sweep summary."""
