# Published DLTPose results (Jadhav & Greenspan, "DLTPose: 6DoF Pose Estimation From Accurate
# Dense Surface Point Estimates", arXiv:2504.07335), shown beside a run's own scores by
# `python -m pipelines.report`.
#
# One entry per dataset preset. Scores are fractions in [0, 1], the way dltpose.eval writes them
# (0.865 = 86.5 %). null means "not recorded": only numbers read from the paper itself belong
# here, each with its source; nothing is estimated or copied from elsewhere.
#
# Keys per dataset:
#   source:     where the numbers come from (paper version, table, figure)
#   setting:    what the paper's numbers were measured with, as far as the source says
#   AR, AR_VSD, AR_MSSD, AR_MSPD, ADD(-S), AUC_ADD-S, AUC_ADD(-S): dataset-level scores
#   per_object: {obj_id: {the same keys}}
#
# The paper evaluates LM, LM-O and YCB-V only; IC-BIN (this project's default) and the other
# BOP datasets have no published DLTPose numbers.

icbin:
  source: "not evaluated in the DLTPose paper"
  setting: null
  AR: null
  AR_VSD: null
  AR_MSSD: null
  AR_MSPD: null
  ADD(-S): null
  AUC_ADD-S: null
  AUC_ADD(-S): null
  per_object: {}

lm:
  source: "arXiv:2504.07335v1, abstract: 'Mean Average Recall' 86.5 % on LM (the v2 abstract no longer quotes it); per-metric and per-object numbers not recorded"
  setting: "as in the paper (the abstract does not say whether with or without ICP)"
  AR: 0.865
  AR_VSD: null
  AR_MSSD: null
  AR_MSPD: null
  ADD(-S): null
  AUC_ADD-S: null
  AUC_ADD(-S): null
  per_object: {}

lmo:
  source: "arXiv:2504.07335v1, abstract: 'Mean Average Recall' 79.7 % on LM-O (the v2 abstract no longer quotes it); per-metric and per-object numbers not recorded"
  setting: "as in the paper (the abstract does not say whether with or without ICP)"
  AR: 0.797
  AR_VSD: null
  AR_MSSD: null
  AR_MSPD: null
  ADD(-S): null
  AUC_ADD-S: null
  AUC_ADD(-S): null
  per_object: {}

ycbv:
  source: "arXiv:2504.07335v1, abstract: 'Mean Average Recall' 89.5 % on YCB-V (the v2 abstract no longer quotes it); per-metric and per-object numbers not recorded"
  setting: "as in the paper (the abstract does not say whether with or without ICP)"
  AR: 0.895
  AR_VSD: null
  AR_MSSD: null
  AR_MSPD: null
  ADD(-S): null
  AUC_ADD-S: null
  AUC_ADD(-S): null
  per_object: {}

tless:
  source: "not evaluated in the DLTPose paper"
  setting: null
  AR: null
  AR_VSD: null
  AR_MSSD: null
  AR_MSPD: null
  ADD(-S): null
  AUC_ADD-S: null
  AUC_ADD(-S): null
  per_object: {}

tudl:
  source: "not evaluated in the DLTPose paper"
  setting: null
  AR: null
  AR_VSD: null
  AR_MSSD: null
  AR_MSPD: null
  ADD(-S): null
  AUC_ADD-S: null
  AUC_ADD(-S): null
  per_object: {}

hb:
  source: "not evaluated in the DLTPose paper"
  setting: null
  AR: null
  AR_VSD: null
  AR_MSSD: null
  AR_MSPD: null
  ADD(-S): null
  AUC_ADD-S: null
  AUC_ADD(-S): null
  per_object: {}

itodd:
  source: "not evaluated in the DLTPose paper"
  setting: null
  AR: null
  AR_VSD: null
  AR_MSSD: null
  AR_MSPD: null
  ADD(-S): null
  AUC_ADD-S: null
  AUC_ADD(-S): null
  per_object: {}
