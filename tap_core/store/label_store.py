"""`LabelStore`, the store callers open: the evaluated episodes and the label log of one
database."""

from __future__ import annotations

import sqlalchemy as sa

from tap_core.store.labels import LabelLog
from tap_core.store.results import ResultsStore
from tap_core.store.schema import episodes_table, labels_table


class LabelStore(ResultsStore, LabelLog):
    """Episodes, evaluation results and failure labels in one SQL database."""

    def counts(self) -> dict[str, int]:
        """Number of episodes, failed episodes, label rows and labelled episodes."""
        with self._read() as conn:
            n_ep = conn.execute(sa.select(sa.func.count()).select_from(episodes_table)).scalar()
            n_fail = conn.execute(
                sa.select(sa.func.count())
                .select_from(episodes_table)
                .where(
                    sa.or_(
                        episodes_table.c.success.is_(None), episodes_table.c.success == sa.false()
                    )
                )
            ).scalar()
            n_lab = conn.execute(
                sa.select(sa.func.count())
                .select_from(labels_table)
                .where(labels_table.c.kind == "label")
            ).scalar()
        labelled = len({lab.episode_id for lab in self.labels()})
        return {
            "episodes": int(n_ep),
            "failures": int(n_fail),
            "label_rows": int(n_lab),
            "labelled_episodes": labelled,
        }
