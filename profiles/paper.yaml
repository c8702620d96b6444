# The paper's comparison (section 5): NFTSMC, E-NFTSMC and E-E-NFTSMC under identical conditions —
# the same arm, model error, disturbance, reference, gains and noise seed — one log each.
description: the paper's section-5 comparison, NFTSMC vs E-NFTSMC vs E-E-NFTSMC, one log each
extends: sim
controllers: [nftsmc, e-nftsmc, e-e-nftsmc]
