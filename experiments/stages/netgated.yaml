# NetGated (Patel et al. 2017): trained with failed-sensor samples (cases 1-5 mixed), as the original trains for resiliency.
network: netgated
cases: [1, 2, 3, 4, 5]
