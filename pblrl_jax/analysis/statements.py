"""The words of a certificate: one sentence per seed (`statement`), naming its confidence, what
it is over, the declared choice it is, and what return it bounds (the clipped return where the
family clips each step's reward inside the cost, with what follows for the true return); and
`TERMS`, what each number of a certificate file means and what it costs."""

from __future__ import annotations


def clipped_return(family) -> bool:
    """Whether the family's costs clip each step's reward (`TaskFamily.reward_range`): then
    every bound is on the return of the clipped rewards, not the env's."""
    return getattr(family, "reward_range", None) is not None


def return_clause(family, fraction: float) -> str:
    """How the bound reads in return units: "" for exact return bounds; for clipped families
    the clipping ranges and the fraction of the certificate's steps clipped, and, where any
    was, that no bound on the unclipped return follows (clipping moves a step's reward into
    its range, up or down: Swimmer-Vel's only ever raises it)."""
    if not clipped_return(family):
        return ""
    lo, hi = family.reward_range
    f_lo, f_hi = family.final_reward_range or family.reward_range
    ranges = f"each step's reward clipped into [{lo:g}, {hi:g}]" + (
        f", the last step's into [{f_lo:g}, {f_hi:g}]" if (f_lo, f_hi) != (lo, hi) else "")
    if fraction > 0:
        tail = (f"{fraction:.2%} of the certificate's steps were clipped, so no bound on the "
                "unclipped return follows")
    else:
        tail = ("no step of the certificate's episodes was clipped; the bound is on the clipped "
                "return all the same")
    return f"; the return is the clipped return ({ranges}): {tail}"


def returns_word(family) -> str:
    """"return" or "clipped return"."""
    return "clipped return" if clipped_return(family) else "return"


def window_statement(x: dict, family, confidence: float) -> str:
    """The one-window posterior certificate of a seed (`certify` FIELDS `x`) as a sentence."""
    lo, hi = family.return_bounds
    learned_at = x["window_start"] + x["window_tasks"]
    return (f"With probability >= {confidence:g} (over the window's tasks and the "
            f"certificate's episodes; the one-window certificate, the declared headline with "
            f"--span off), the distribution learned at task {learned_at} has expected "
            f"zero-shot cost <= {x['posterior_bound']:.4f} on a new task, i.e. expected "
            f"{returns_word(family)} >= {x['posterior_return_guarantee']:.4g} (cost "
            f"range {lo:g}..{hi:g}{return_clause(family, x['clipped_step_fraction'])})"
            + ("; VACUOUS: this says nothing useful" if x["vacuous"] else ""))


def span_statement(x: dict, family, confidence: float) -> str:
    """A seed's span certificate (`SPAN_FIELDS` `x`) as a sentence."""
    lo, hi = family.return_bounds
    return (f"With probability >= {confidence:g} (over the tasks since task {x['span_start']} "
            f"and the certificate's episodes; the span certificate, the declared headline, "
            f"best of {len(x['span_candidates'])} span lengths declared beforehand, all paid "
            f"for), the distribution learned at task {x['span_tasks_trained']} has expected "
            f"zero-shot cost <= {x['span_bound']:.4f} on a new task, i.e. expected "
            f"{returns_word(family)} >= {x['span_return_guarantee']:.4g} (cost range "
            f"{lo:g}..{hi:g}; span of the last {x['span_tasks']} tasks, prior fixed before task "
            f"{x['span_start']}{return_clause(family, x['span_clipped_step_fraction'])})"
            + ("; VACUOUS: this says nothing useful" if x["span_vacuous"] else ""))


# What each number of a certificate file means and what it costs (the file's "terms").
TERMS = {
    "statement": "the seed's headline: the span certificate where spans are certified, the "
                 "posterior certificate with --span off, fixed by the flags before any bound is "
                 "computed (statement_of names it); probability statement_confidence = "
                 "1 - 2 delta. Reading the smaller of span_bound and posterior_bound instead is "
                 "a statement at 1 - 4 delta only",
    "posterior_bound": "C_D(P_{k+1}) <= kl^-1(S, (KL(P_{k+1} || P0_k) + ln(2 sqrt(N) K/delta)) "
                       "/ N) with S = kl^-1(c_L, ln(1/delta)/(N L)) from L fresh thetas of "
                       "P_{k+1} on each re-created task of window k, K = window_choices; "
                       "probability 1 - 2 delta",
    "posterior_return_guarantee": "lo + (1 - posterior_bound)(hi - lo): the guaranteed expected "
                                  "zero-shot (cost) return of P_{k+1}; of the clipped return "
                                  "where return_guarantee_clipped",
    "test_bound_pk": "kl^-1(window_cost, ln(K/delta)/N): test-set bound for P_k, which was fixed "
                     "before window k; probability 1 - delta",
    "bound_sqrt": "eq. 5 on window k's recorded mean cost (P_k, prior P0_k) at delta: the "
                  "training-time objective; with a fixed N it holds wherever test_bound_pk does "
                  "(no budget of its own), under adaptive N it is a diagnostic, not a statement",
    "bound_klinv": "kl-inverse form of the same (as bound_sqrt: covered by test_bound_pk with a "
                   "fixed N, a diagnostic under adaptive N)",
    "bound_klinv_mc": "kl^-1(kl^-1(window_cost, ln(2K/delta)/N), (KL(P_k || P0_k) + "
                      "ln(2 sqrt(N) K/delta)) / N): at least test_bound_pk's inverse, so it "
                      "holds wherever test_bound_pk does (no budget of its own)",
    "heldout_test_bound": "kl^-1(held-out mean cost of P_k, ln(1/delta)/M); probability 1 - delta",
    "posterior_heldout_test_bound": "kl^-1(held-out mean cost of P_{k+1}, ln(1/delta)/M); "
                                    "probability 1 - delta",
    "heldout_cost_se": "standard error of heldout_cost (sample std, ddof 1, / sqrt(M)); "
                       "posterior_heldout_cost_se likewise: the held-out costs are estimates, "
                       "mean +- 1.96 se their ~95% interval",
    "heldout_below": "heldout_below_bound_klinv, heldout_below_bound_klinv_mc, "
                     "posterior_heldout_below, span_heldout_below: whether a held-out mean (an "
                     "estimate) lies below a bound. A sanity check, not a test: a valid bound "
                     "may lie below a noisy mean by a few se",
    "span_bound": "min over the declared span lengths n of kl^-1(S_n, (KL(P_{k+1} || P0(T - n)) "
                  "+ ln(2 sqrt(n) J/delta)) / n), S_n = kl^-1(c_L, ln(J/delta)/(n L)) on the last "
                  "n tasks, P0(T - n) the prior in force before them, J candidates (unavailable "
                  "ones included); probability 1 - 2 delta for all J at once",
    "window_choices": "K, adaptive N: the windows the last closed one could be (n_max x the "
                      "lengths the loop's rule reaches); posterior_bound's Maurer step, "
                      "test_bound_pk and bound_klinv_mc take delta / K; 1 for a fixed N",
    "return_guarantee_clipped": "the family clips each step's reward inside the cost: every "
                                "return guarantee is on the clipped return; where "
                                "clipped_step_fraction (span_clipped_step_fraction) > 0, no "
                                "bound on the unclipped return follows",
    "vacuous": "posterior_bound >= 0.99, or >= the initial policy's cost (its first window's)",
    "joint_statements": "every statement this file holds, with its budget: windows x seeds x "
                        "(2 delta for span_bound and posterior_bound, delta for each test-set "
                        "bound, 0 for those covered by test_bound_pk); joint_confidence = 1 - "
                        "the sum, the probability that all hold at once",
    "union": "each window's statements hold with their own confidence; K windows read together "
             "need delta / K each (--all --union), and joint_statements then counts all K",
}
