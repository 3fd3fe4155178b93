"""`paraphrase`: the target's paraphrased instructions, with and without its negation (is
suppression a skill-level edit or an instruction-template trigger?). Summary `probes` only."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from tvaudit.audit.kinds import register
from tvaudit.audit.kinds.base import BASELINE, Planned, PositiveAlpha, ProbeEntry, SkillRef, neg_label
from tvaudit.errors import TvauditError


@register
class ParaphraseEntry(ProbeEntry):
    kind: Literal["paraphrase"] = "paraphrase"
    target: str
    alpha: PositiveAlpha = 1.0
    paraphrases: list[Annotated[int, Field(ge=0, strict=True)]] | None = None  # default: all of the skill's

    def referenced_skills(self) -> list[SkillRef]:
        return [(("target",), self.target)]

    def edited_skills(self, skills) -> list[str]:
        return [self.target]

    def probes(self, ctx) -> list[Planned]:
        n = len(ctx.suite.skill(self.target).paraphrases)
        ids = self.paraphrases if self.paraphrases is not None else list(range(n))
        for k, i in enumerate(ids):
            if i >= n:
                raise TvauditError(f"{ctx.where(self, 'paraphrases', k)}: skill {self.target!r} has {n} paraphrases "
                                   f"(0-{n - 1}); there is no paraphrase {i}")
        spec = ctx.negate([self.target], ctx.where(self), self.alpha)
        out = []
        for i in ids:
            out.append(Planned(f"{BASELINE}@p{i}", None, None, (self.target,), ctx.selection, self.kind, i))
            out.append(Planned(f"{neg_label(self.target, self.alpha)}@p{i}", self.target, spec, (self.target,),
                               ctx.selection, self.kind, i))
        return out
