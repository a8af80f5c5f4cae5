**Main block: final return, mean ± std over seeds (expert-normalised mean)**, seeds 100, 101:

.. list-table::
   :header-rows: 1

   * - domain
     - task
     - SAC from scratch
     - SEMDICE, default hand-off
     - SEMDICE data, fresh actor
     - SEMDICE actor + data
     - SEMDICE actor + data without offline warm-up
     - step 0: scratch / warm-anchor / data / semdice+data / semdice+data-warmup
   * - walker
     - stand
     - 176.5 ± 6.3 (0.179)
     - 283.5 ± 8.7 (0.288)
     - 183.4 ± 63.8 (0.186)
     - 345.0 ± 9.4 (0.351)
     - 369.3 ± 41.6 (0.375)
     - 139.0 / 335.1 / 139.0 / 335.1 / 335.1
   * - walker
     - walk
     - 24.5 ± 1.7 (0.025)
     - 135.6 ± 34.0 (0.140)
     - 42.4 ± 1.4 (0.044)
     - 154.5 ± 26.1 (0.159)
     - 168.4 ± 6.6 (0.173)
     - 24.4 / 171.8 / 24.4 / 171.8 / 171.8
   * - quadruped
     - stand
     - 150.4 ± 114.1 (0.164)
     - 95.0 ± 18.9 (0.103)
     - 230.1 ± 77.1 (0.250)
     - 265.3 ± 56.0 (0.288)
     - 244.3 ± 23.5 (0.265)
     - 283.7 / 77.0 / 283.7 / 77.0 / 77.0
   * - quadruped
     - walk
     - 98.5 ± 30.4 (0.114)
     - 156.4 ± 4.7 (0.181)
     - 142.2 ± 12.4 (0.164)
     - 66.0 ± 45.6 (0.076)
     - 34.0 ± 1.7 (0.039)
     - 141.6 / 35.8 / 141.6 / 35.8 / 35.8
   * - IQM [95 % CI]
     - 4 tasks x 2 seeds
     - 100.9 [52.2, 152.7]
     - 149.1 [129.0, 165.3]
     - 139.3 [124.7, 194.7]
     - 209.9 [168.9, 250.9]
     - 206.3 [191.3, 221.4]
     - 
   * - IQM [95 % CI]
     - expert-normalised
     - 0.110 [0.059, 0.164]
     - 0.165 [0.143, 0.180]
     - 0.154 [0.136, 0.208]
     - 0.222 [0.180, 0.266]
     - 0.219 [0.203, 0.236]
     - 
   * - optimality gap [95 % CI]
     - expert-normalised
     - 0.880 [0.840, 0.919]
     - 0.822 [0.808, 0.836]
     - 0.839 [0.802, 0.876]
     - 0.781 [0.753, 0.810]
     - 0.787 [0.770, 0.804]
     - 
   * - return / step 0, mean after step 0
     - 
     - 0.912
     - 1.206
     - 0.940
     - 1.605
     - 1.287
     - 

* Probability of improvement, P(warm-anchor > scratch) on the expert-normalised scores: 0.88 [0.75, 1.00]
* Probability of improvement, P(warm-anchor > data) on the expert-normalised scores: 0.69 [0.50, 0.75]
* Probability of improvement, P(warm-anchor > semdice+data) on the expert-normalised scores: 0.31 [0.25, 0.50]
* Probability of improvement, P(warm-anchor > semdice+data-warmup) on the expert-normalised scores: 0.31 [0.25, 0.50]

**Coverage of the data arms' buffers**:

.. list-table::
   :header-rows: 1

   * - pre-trained buffer
     - state entropy (nats)
   * - quadruped_seed100
     - 145.0
   * - quadruped_seed101
     - 143.8
   * - walker_seed100
     - 39.0
   * - walker_seed101
     - 39.4

**The rule for the default**, final return / max(scratch, step 0) per task:

.. list-table::
   :header-rows: 1

   * - arm
     - walker stand
     - walker walk
     - quadruped stand
     - quadruped walk
     - score
     - qualifies
   * - SEMDICE, default hand-off
     - 283.5 / 335.1 = 0.85
     - 135.6 / 171.8 = 0.79
     - 95.0 / 150.4 = 0.63 (below 0.9 × scratch)
     - 156.4 / 98.5 = 1.59
     - 0.964
     - no
   * - SEMDICE data, fresh actor
     - 183.4 / 335.1 = 0.55
     - 42.4 / 171.8 = 0.25
     - 230.1 / 150.4 = 1.53
     - 142.2 / 98.5 = 1.44
     - 0.942
     - yes
   * - SEMDICE actor + data
     - 345.0 / 335.1 = 1.03
     - 154.5 / 171.8 = 0.90
     - 265.3 / 150.4 = 1.76
     - 66.0 / 98.5 = 0.67 (below 0.9 × scratch)
     - 1.091
     - no

The default stays ``warm-anchor``.
