# Published DLTPose results (Jadhav & Greenspan, "DLTPose: 6DoF Pose Estimation From Accurate
# Dense Surface Point Estimates", arXiv:2504.07335; the LaTeX source is in ../shared/paper/),
# shown beside a run's own scores by `python -m pipelines.report`.
#
# Source of every number: Table 1 of the paper (tab:bop_ar), "Mean AR" per dataset for DLTPose
# with and without ICP, and the ADD(-S) / AUC of ADD(-S) columns of the same table for LM, LM-O
# and YCB-V. Scores are fractions in [0, 1], the way dltpose.eval writes them (0.839 = 83.9 %).
# null means "not in the paper": nothing is estimated or copied from elsewhere.
#
# Keys per dataset:
#   source:       where the numbers come from
#   setting:      what the paper's numbers were measured with, as far as it says
#   with_icp:     {AR, AR_VSD, AR_MSSD, AR_MSPD, ADD(-S), AUC_ADD-S, AUC_ADD(-S)}: dataset level, with ICP
#   without_icp:  the same keys, the network's surface points alone (RANSAC-Umeyama, no ICP)
#   per_object:   {obj_id: {with_icp: {...}, without_icp: {...}}} (none recorded)
#
# The table's average over the seven BOP core datasets (LM excluded) reads 0.839 with ICP and 0.777
# without; the mean of its seven columns is 0.777 without ICP but 0.859 with ICP (the printed 0.839
# repeats the T-LESS and IC-BIN figure). The per-dataset numbers below are as printed.

icbin:
  source: "arXiv:2504.07335, Table 1 (tab:bop_ar): IC-BIN Mean AR with ICP and without ICP"
  setting: "the BOP protocol on the dataset's test set, one DLTPose network and one Mask R-CNN (ImageNet-pretrained) per object; trained on purely synthetic images (IC-BIN has no real training or validation images)"
  with_icp:
    AR: 0.839
    AR_VSD: null
    AR_MSSD: null
    AR_MSPD: null
    ADD(-S): null
    AUC_ADD-S: null
    AUC_ADD(-S): null
  without_icp:
    AR: 0.698
    AR_VSD: null
    AR_MSSD: null
    AR_MSPD: null
    ADD(-S): null
    AUC_ADD-S: null
    AUC_ADD(-S): null
  per_object: {}

lm:
  source: "arXiv:2504.07335, Table 1 (tab:bop_ar): LM Mean AR with ICP and without ICP, and its ADD(-S) column"
  setting: "the BOP protocol on the dataset's test set, one DLTPose network and one Mask R-CNN (ImageNet-pretrained) per object; training data expanded with BOP's physics-based renders and PVNet-rendering augmentation"
  with_icp:
    AR: 0.865
    AR_VSD: null
    AR_MSSD: null
    AR_MSPD: null
    ADD(-S): 0.999
    AUC_ADD-S: null
    AUC_ADD(-S): null
  without_icp:
    AR: 0.825
    AR_VSD: null
    AR_MSSD: null
    AR_MSPD: null
    ADD(-S): 0.990
    AUC_ADD-S: null
    AUC_ADD(-S): null
  per_object: {}

lmo:
  source: "arXiv:2504.07335, Table 1 (tab:bop_ar): LM-O Mean AR with ICP and without ICP, and its ADD(-S) column"
  setting: "the BOP protocol on the dataset's test set, one DLTPose network and one Mask R-CNN (ImageNet-pretrained) per object; training data expanded with BOP's physics-based renders and PVNet-rendering augmentation"
  with_icp:
    AR: 0.800
    AR_VSD: null
    AR_MSSD: null
    AR_MSPD: null
    ADD(-S): 0.910
    AUC_ADD-S: null
    AUC_ADD(-S): null
  without_icp:
    AR: 0.725
    AR_VSD: null
    AR_MSSD: null
    AR_MSPD: null
    ADD(-S): 0.836
    AUC_ADD-S: null
    AUC_ADD(-S): null
  per_object: {}

ycbv:
  source: "arXiv:2504.07335, Table 1 (tab:bop_ar): YCB-V Mean AR with ICP and without ICP, and its AUC_ADD(-S) column"
  setting: "the BOP protocol on the dataset's test set, one DLTPose network and one Mask R-CNN (ImageNet-pretrained) per object; training images not detailed beyond the BOP protocol"
  with_icp:
    AR: 0.909
    AR_VSD: null
    AR_MSSD: null
    AR_MSPD: null
    ADD(-S): null
    AUC_ADD-S: null
    AUC_ADD(-S): 0.974
  without_icp:
    AR: 0.781
    AR_VSD: null
    AR_MSSD: null
    AR_MSPD: null
    ADD(-S): null
    AUC_ADD-S: null
    AUC_ADD(-S): 0.943
  per_object: {}

tless:
  source: "arXiv:2504.07335, Table 1 (tab:bop_ar): T-LESS Mean AR with ICP and without ICP"
  setting: "the BOP protocol on the dataset's test set, one DLTPose network and one Mask R-CNN (ImageNet-pretrained) per object; training images not detailed beyond the BOP protocol"
  with_icp:
    AR: 0.839
    AR_VSD: null
    AR_MSSD: null
    AR_MSPD: null
    ADD(-S): null
    AUC_ADD-S: null
    AUC_ADD(-S): null
  without_icp:
    AR: 0.778
    AR_VSD: null
    AR_MSSD: null
    AR_MSPD: null
    ADD(-S): null
    AUC_ADD-S: null
    AUC_ADD(-S): null
  per_object: {}

tudl:
  source: "arXiv:2504.07335, Table 1 (tab:bop_ar): TUDL Mean AR with ICP and without ICP"
  setting: "the BOP protocol on the dataset's test set, one DLTPose network and one Mask R-CNN (ImageNet-pretrained) per object; training images not detailed beyond the BOP protocol"
  with_icp:
    AR: 0.972
    AR_VSD: null
    AR_MSSD: null
    AR_MSPD: null
    ADD(-S): null
    AUC_ADD-S: null
    AUC_ADD(-S): null
  without_icp:
    AR: 0.968
    AR_VSD: null
    AR_MSSD: null
    AR_MSPD: null
    ADD(-S): null
    AUC_ADD-S: null
    AUC_ADD(-S): null
  per_object: {}

hb:
  source: "arXiv:2504.07335, Table 1 (tab:bop_ar): HB Mean AR with ICP and without ICP"
  setting: "the BOP protocol on the dataset's test set, one DLTPose network and one Mask R-CNN (ImageNet-pretrained) per object; trained with the real images of its validation set (no real training images)"
  with_icp:
    AR: 0.929
    AR_VSD: null
    AR_MSSD: null
    AR_MSPD: null
    ADD(-S): null
    AUC_ADD-S: null
    AUC_ADD(-S): null
  without_icp:
    AR: 0.860
    AR_VSD: null
    AR_MSSD: null
    AR_MSPD: null
    ADD(-S): null
    AUC_ADD-S: null
    AUC_ADD(-S): null
  per_object: {}

itodd:
  source: "arXiv:2504.07335, Table 1 (tab:bop_ar): ITODD Mean AR with ICP and without ICP"
  setting: "the BOP protocol on the dataset's test set, one DLTPose network and one Mask R-CNN (ImageNet-pretrained) per object; trained with the real images of its validation set (no real training images)"
  with_icp:
    AR: 0.722
    AR_VSD: null
    AR_MSSD: null
    AR_MSPD: null
    ADD(-S): null
    AUC_ADD-S: null
    AUC_ADD(-S): null
  without_icp:
    AR: 0.626
    AR_VSD: null
    AR_MSSD: null
    AR_MSPD: null
    ADD(-S): null
    AUC_ADD-S: null
    AUC_ADD(-S): null
  per_object: {}
