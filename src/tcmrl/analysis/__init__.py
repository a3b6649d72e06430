"""Analyses of the paper (SPEC §6): context metrics (Table 1), t-SNE (Figures 1/5/10), reports
(Tables 2-5, 8, 9, Figure 9) and the loss landscape (Table 7, Figure 11)."""
